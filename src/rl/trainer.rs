//! The Double-DQN trainer: vectorised epsilon-greedy collection on the training phantoms, replay,
//! updates, periodic validation with the stop rule (best weights kept), checkpoints every N
//! transitions and `--resume`, the training MCAP (`/rl/step` sampled, `/episode` per episode),
//! the learning curves (JSON + PNG) and a progress bar. Ctrl-C stops at the next vector step
//! with the log finished and a checkpoint written.
//!
//! Everything random derives from the config's seed: network init (`tch::manual_seed`), the
//! environments' resets (`util::rng(seed, 1000 + i)`), exploration and replay sampling
//! (`util::rng(seed, 1)`), validation starts (`util::rng(seed ^ VAL_SALT, i)`). A checkpoint holds
//! every piece of state (networks, Adam moments, replay, RNG positions, episodes in progress), so
//! a resumed run continues exactly as the uninterrupted one would have.

use super::agent::{save_agent, AgentConfig, TrainedInfo};
use super::checkpoint::{pose_from_raw, pose_raw, set_word_pos, word_pos, CheckpointState, EnvSnapshot, Pending};
use super::config::RlConfig;
use super::curve::{Curve, EpisodePoint, ValPoint};
use super::dqn::{n_step_return, DqnLearner};
use super::eval::{DqnPolicy, EvalSet, EvalSummary};
use super::explore::EpsilonSchedule;
use super::obs::{obs_dim, ObsBuilder};
use super::plot;
use super::qnet::{argmax, QAgent};
use super::replay::{Batch, ReplayBuffer};
use crate::anatomy::Priors;
use crate::logs::{topics, LogWriter, Stamp, UsviewMetadata};
use crate::mdp::{phantom_volumes, EnvVolume};
use crate::mdp::{EpisodeMode, InitMode, ProbeEnv, VecEnv};
use crate::sim::{Action, NUM_ACTIONS};
use crate::util::{self, Rng};
use crate::volume::phantom::PhantomConfig;
use crate::volume::reference::ReferenceConfig;
use anyhow::{bail, Context, Result};
use rand::RngExt;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Salt of the validation episodes' seed.
pub(super) const VAL_SALT: u64 = 0x5641_4c49_4441_5445;
/// How to run a training (not part of the config: it does not change the result).
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// Run folder.
    pub out: PathBuf,
    /// Continue from `out/checkpoint`.
    pub resume: bool,
    /// Threads for the environments (libtorch's are set by the caller).
    pub threads: usize,
    /// Show a progress bar.
    pub progress: bool,
    /// Stop after this many transitions in this invocation (tests of `--resume`); `None` = run
    /// to `train.total_steps`.
    pub stop_after: Option<usize>,
}

/// What a training run did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainSummary {
    pub out: PathBuf,
    pub steps: usize,
    pub updates: usize,
    pub episodes: usize,
    pub wall_secs: f64,
    /// Transitions per second of this invocation.
    pub steps_per_sec: f64,
    pub interrupted: bool,
    pub best: Option<ValPoint>,
    pub last: Option<ValPoint>,
    /// Training success rate of the last 100 episodes.
    pub train_success_last100: f64,
    pub resumed_from: Option<usize>,
}

/// The `/rl/step` record.
#[derive(Serialize)]
struct StepRecord<'a> {
    global_step: usize,
    env: usize,
    env_episode: usize,
    step: usize,
    action: u8,
    explored: bool,
    q_values: &'a [f32],
    reward: f64,
    epsilon: f64,
    state: [f32; 7],
}

/// The `/episode` record.
#[derive(Serialize)]
struct EpisodeRecord<'a> {
    #[serde(flatten)]
    point: &'a EpisodePoint,
    env_episode: usize,
    phase: &'static str,
}

/// Training state of one run.
struct Run<'a> {
    cfg: &'a RlConfig,
    opts: &'a TrainOptions,
    priors: Arc<Priors>,
    venv: VecEnv,
    obs: Vec<ObsBuilder>,
    ep_return: Vec<f64>,
    env_episode: Vec<usize>,
    pending: Vec<VecDeque<Pending>>,
    learner: DqnLearner,
    replay: ReplayBuffer,
    rng: Rng,
    val: EvalSet,
    step: usize,
    episodes: usize,
    loss_sum: f64,
    loss_n: usize,
    best: Option<ValPoint>,
    curve: Curve,
    log: LogWriter,
}

/// Train per `cfg` into `opts.out` with `priors`. See the module documentation.
pub fn train(cfg: &RlConfig, priors: &Priors, opts: &TrainOptions) -> Result<TrainSummary> {
    cfg.validate()?;
    let t0 = Instant::now();
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let resume = match opts.resume {
        true => Some(CheckpointState::read(&opts.out, cfg)?),
        false => None,
    };
    util::write_atomic(&opts.out.join("config.toml"), cfg.to_toml_string()?.as_bytes())?;
    let priors_text = priors.to_toml_string()?;
    util::write_atomic(&opts.out.join("priors.toml"), priors_text.as_bytes())?;
    let resumed_from = resume.as_ref().map(|(_, st)| st.step);
    let mut run = Run::new(cfg, priors, opts, resume)?;
    let start_step = run.step;
    let interrupted = run.loop_until_done(t0)?;
    run.finish(t0, start_step, interrupted, resumed_from)
}

/// Volumes shared by the environments.
type Volumes = Arc<[EnvVolume]>;

/// The training and validation volumes of `cfg` (a beating heart trains and validates on the
/// phantoms' cines).
fn env_volumes(cfg: &RlConfig) -> Result<(Volumes, Volumes)> {
    let (pc, rc) = (PhantomConfig::default(), ReferenceConfig::default());
    let volumes = |seeds: &[u64]| match cfg.env.heart_rate_bpm {
        Some(_) => crate::mdp::beating_phantom_volumes(seeds, &pc, &rc, crate::volume::cine::CINE_PHASES),
        None => phantom_volumes(seeds, &pc, &rc),
    };
    Ok((
        volumes(&cfg.train_seed_list()?)?.into(),
        volumes(&cfg.val_seed_list()?)?.into(),
    ))
}

/// The per-environment progress of a run and its counters: fresh, or restored from a checkpoint.
struct Progress {
    obs: Vec<ObsBuilder>,
    ep_return: Vec<f64>,
    env_episode: Vec<usize>,
    pending: Vec<VecDeque<Pending>>,
    step: usize,
    episodes: usize,
    loss_sum: f64,
    loss_n: usize,
    best: Option<ValPoint>,
    curve: Curve,
}

impl Progress {
    /// Every environment reset, nothing done yet.
    fn fresh(cfg: &RlConfig, venv: &mut VecEnv) -> Result<Self> {
        let n = cfg.train.num_envs;
        let mut obs: Vec<ObsBuilder> = (0..n).map(|_| ObsBuilder::new(cfg.network.history)).collect();
        for (b, s) in obs.iter_mut().zip(venv.reset()?) {
            b.reset(s);
        }
        Ok(Self {
            obs,
            ep_return: vec![0.0; n],
            env_episode: vec![0; n],
            pending: vec![VecDeque::new(); n],
            step: 0,
            episodes: 0,
            loss_sum: 0.0,
            loss_n: 0,
            best: None,
            curve: Curve::default(),
        })
    }

    /// The environments, learner, replay and exploration RNG put back where checkpoint `st`
    /// (in `dir`) left them.
    fn restore(
        st: CheckpointState,
        dir: &Path,
        venv: &mut VecEnv,
        learner: &mut DqnLearner,
        replay: &mut ReplayBuffer,
        rng: &mut Rng,
    ) -> Result<Self> {
        learner.load(dir, st.updates)?;
        replay.load(&dir.join("replay.safetensors"))?;
        set_word_pos(rng, &st.rng_word_pos)?;
        let n = venv.envs().len();
        if st.envs.len() != n {
            bail!("checkpoint has {} environments, the config {n}", st.envs.len());
        }
        let mut p = Self {
            obs: Vec::with_capacity(n),
            ep_return: Vec::with_capacity(n),
            env_episode: Vec::with_capacity(n),
            pending: Vec::with_capacity(n),
            step: st.step,
            episodes: st.episodes,
            loss_sum: st.loss_sum,
            loss_n: st.loss_n,
            best: st.best,
            curve: st.curve,
        };
        for (e, snap) in venv.envs_mut().iter_mut().zip(st.envs) {
            e.restore(
                snap.volume,
                pose_from_raw(snap.pose),
                snap.t,
                snap.holds,
                snap.initial_level,
            );
            if let Some(t) = snap.time_s {
                e.restore_time(t);
            }
            if let Some(px) = snap.blind_px {
                e.restore_blind_px(px);
            }
            set_word_pos(e.rng_mut(), &snap.rng_word_pos)?;
            p.obs.push(snap.obs);
            p.ep_return.push(snap.episode_return);
            p.env_episode.push(snap.env_episode);
            p.pending.push(snap.pending.into_iter().collect());
        }
        Ok(p)
    }
}

impl<'a> Run<'a> {
    /// The environments, networks (from the seed), replay and validation set of a run, fresh or
    /// restored from `resume`, and its training log.
    fn new(
        cfg: &'a RlConfig,
        priors: &Priors,
        opts: &'a TrainOptions,
        resume: Option<(PathBuf, CheckpointState)>,
    ) -> Result<Self> {
        let (train_vols, val_vols) = env_volumes(cfg)?;
        let priors = Arc::new(priors.clone());
        let envs = (0..cfg.train.num_envs)
            .map(|i| {
                let init = if i < cfg.train.phantom_like_envs {
                    InitMode::PhantomLike
                } else {
                    InitMode::Apex
                };
                ProbeEnv::new(
                    train_vols.clone(),
                    priors.clone(),
                    &cfg.train_env(),
                    EpisodeMode::Train,
                    init,
                    util::rng(cfg.seed, 1000 + i as u64),
                )
                .map(|e| e.with_blind_spot(cfg.train.blind_spot))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut venv = VecEnv::new(envs, opts.threads)?;
        let dim = obs_dim(cfg.network.history);
        let (online, target) = util::with_torch_seed(cfg.seed, || {
            let online = QAgent::new(dim, &cfg.network);
            (online, QAgent::new(dim, &cfg.network))
        });
        let mut learner = DqnLearner::new(online, target, &cfg.dqn)?;
        let mut replay = ReplayBuffer::new(cfg.dqn.replay_capacity, dim);
        let mut rng = util::rng(cfg.seed, 1);
        let val = EvalSet::new(
            val_vols,
            priors.clone(),
            &cfg.env,
            InitMode::Apex,
            cfg.train.eval_episodes,
            cfg.seed ^ VAL_SALT,
        )?;
        let resumed_from = resume.as_ref().map(|(_, st)| st.step);
        let p = match resume {
            Some((dir, st)) => Progress::restore(st, &dir, &mut venv, &mut learner, &mut replay, &mut rng)?,
            None => Progress::fresh(cfg, &mut venv)?,
        };
        let log_name = match resumed_from {
            Some(s) => format!("train-resume-{s}.mcap"),
            None => "train.mcap".to_string(),
        };
        let meta = UsviewMetadata::new("train-rl", cfg.env.geometry(), serde_json::to_value(cfg)?);
        let log = LogWriter::create(opts.out.join(&log_name), &meta)?;
        Ok(Run {
            cfg,
            opts,
            priors,
            venv,
            obs: p.obs,
            ep_return: p.ep_return,
            env_episode: p.env_episode,
            pending: p.pending,
            learner,
            replay,
            rng,
            val,
            step: p.step,
            episodes: p.episodes,
            loss_sum: p.loss_sum,
            loss_n: p.loss_n,
            best: p.best,
            curve: p.curve,
            log,
        })
    }

    /// The end of a run (finished or interrupted): a final validation when it finished, the
    /// checkpoint, `last` (and `best` if no validation chose one) weights, the curves, the log
    /// and `summary.json`.
    fn finish(
        mut self,
        t0: Instant,
        start_step: usize,
        interrupted: bool,
        resumed_from: Option<usize>,
    ) -> Result<TrainSummary> {
        let (cfg, opts) = (self.cfg, self.opts);
        // At the end of training, a final validation unless the last vector step just did one
        // (not when stopped early: a resumed run then continues exactly as an uninterrupted one).
        let finished = self.step >= cfg.train.total_steps;
        if finished && self.curve.evals.last().map(|e| e.step) != Some(self.step) {
            self.validate()?;
        }
        self.checkpoint()?;
        self.save_weights("last.safetensors", self.curve.evals.last().cloned())?;
        if self.best.is_none() {
            let last = self.curve.evals.last().cloned();
            self.save_weights("best.safetensors", last.clone())?;
            self.best = last;
        }
        self.write_curves()?;
        self.log.finish()?;
        let wall_secs = t0.elapsed().as_secs_f64();
        let last100 = &self.curve.episodes[self.curve.episodes.len().saturating_sub(100)..];
        let summary = TrainSummary {
            out: opts.out.clone(),
            steps: self.step,
            updates: self.learner.updates,
            episodes: self.episodes,
            wall_secs,
            steps_per_sec: (self.step - start_step) as f64 / wall_secs.max(1e-9),
            interrupted,
            best: self.best.clone(),
            last: self.curve.evals.last().cloned(),
            train_success_last100: last100.iter().filter(|e| e.success).count() as f64 / last100.len().max(1) as f64,
            resumed_from,
        };
        util::write_atomic(
            &opts.out.join("summary.json"),
            serde_json::to_string_pretty(&summary)?.as_bytes(),
        )?;
        Ok(summary)
    }
}

/// Scratch buffers of the collection loop (one allocation per run).
struct StepBuffers {
    obs: Vec<f32>,
    next: Vec<f32>,
    batch: Batch,
    actions: Vec<Action>,
    explored: Vec<bool>,
}

impl Run<'_> {
    /// Collect and learn until `total_steps`, `stop_after` or Ctrl-C; true when interrupted.
    fn loop_until_done(&mut self, t0: Instant) -> Result<bool> {
        let cfg = self.cfg;
        let n = cfg.train.num_envs;
        let dim = obs_dim(cfg.network.history);
        let sched = EpsilonSchedule {
            start: cfg.dqn.eps_start,
            end: cfg.dqn.eps_end,
            decay_steps: cfg.dqn.eps_decay_steps,
        };
        let end = match self.opts.stop_after {
            Some(k) => (self.step + k).min(cfg.train.total_steps),
            None => cfg.train.total_steps,
        };
        let pb = if self.opts.progress {
            util::progress(cfg.train.total_steps as u64, "train-rl")
        } else {
            indicatif::ProgressBar::hidden()
        };
        pb.set_position(self.step as u64);
        let mut bufs = StepBuffers {
            obs: vec![0f32; n * dim],
            next: vec![0f32; dim],
            batch: Batch::default(),
            actions: vec![Action(0); n],
            explored: vec![false; n],
        };
        while self.step < end {
            if util::interrupted() {
                pb.abandon_with_message("interrupted");
                return Ok(true);
            }
            let eps = sched.value(self.step);
            let before = self.step;
            self.collect(eps, &mut bufs)?;
            self.step += n;
            self.learn(&mut bufs.batch)?;
            self.report(before, end, eps, t0, &pb)?;
        }
        pb.finish_and_clear();
        Ok(false)
    }

    /// One vector step: epsilon-greedy actions for every environment, the transitions into the
    /// replay (through the n-step queues), `/rl/step` and `/episode` records, episode ends.
    fn collect(&mut self, eps: f64, bufs: &mut StepBuffers) -> Result<()> {
        let dim = obs_dim(self.cfg.network.history);
        for (i, b) in self.obs.iter().enumerate() {
            b.write(&mut bufs.obs[i * dim..(i + 1) * dim]);
        }
        let q = self.learner.online.q_values(&bufs.obs)?;
        for (i, q_i) in q.chunks_exact(NUM_ACTIONS).enumerate() {
            bufs.explored[i] = self.rng.random::<f64>() < eps;
            bufs.actions[i] = if bufs.explored[i] {
                Action(self.rng.random_range(0..NUM_ACTIONS as u8))
            } else {
                Action(argmax(q_i) as u8)
            };
        }
        let results = self.venv.step(&bufs.actions)?;
        let mut ended_any = false;
        for (i, (r, end_info)) in results.into_iter().enumerate() {
            let global = self.step + i;
            let action = bufs.actions[i];
            self.obs[i].push(action, r.next_state);
            self.obs[i].write(&mut bufs.next);
            self.pending[i].push_back(Pending {
                obs: bufs.obs[i * dim..(i + 1) * dim].to_vec(),
                action: action.0,
                reward: r.reward,
            });
            self.flush_pending(i, &bufs.next, r.terminated, r.done());
            self.ep_return[i] += r.reward;
            if global.is_multiple_of(self.cfg.train.log_step_every) {
                let rec = StepRecord {
                    global_step: global,
                    env: i,
                    env_episode: self.env_episode[i],
                    step: end_info.map(|e| e.steps).unwrap_or_else(|| self.venv.envs()[i].steps()),
                    action: action.0,
                    explored: bufs.explored[i],
                    q_values: &q[i * NUM_ACTIONS..(i + 1) * NUM_ACTIONS],
                    reward: r.reward,
                    epsilon: eps,
                    state: r.next_state,
                };
                self.log.write_json(
                    topics::RL_STEP,
                    Stamp::new(global as u32, global as u64 * 1_000_000),
                    &rec,
                )?;
            }
            if let Some(e) = end_info {
                ended_any = true;
                self.end_episode(i, &e, eps)?;
            }
        }
        if ended_any {
            self.loss_sum = 0.0;
            self.loss_n = 0;
        }
        Ok(())
    }

    /// Environment `i` finished an episode during the vector step at `self.step`: record it and
    /// start the next from its new initial state.
    fn end_episode(&mut self, i: usize, e: &crate::mdp::EpisodeEnd, eps: f64) -> Result<()> {
        let n = self.cfg.train.num_envs;
        let global = self.step + i;
        let point = EpisodePoint {
            episode: self.episodes,
            step: self.step + n,
            env: i,
            volume: e.volume,
            episode_return: self.ep_return[i],
            success: e.success,
            steps: e.steps,
            epsilon: eps,
            loss: (self.loss_n > 0).then(|| self.loss_sum / self.loss_n as f64),
            initial_level: e.initial_level,
            plane_error_deg: e.plane_error_deg,
        };
        let rec = EpisodeRecord {
            point: &point,
            env_episode: self.env_episode[i],
            phase: "train",
        };
        self.log.write_json(
            topics::EPISODE,
            Stamp::new(global as u32, global as u64 * 1_000_000),
            &rec,
        )?;
        self.curve.episodes.push(point);
        self.episodes += 1;
        self.env_episode[i] += 1;
        self.ep_return[i] = 0.0;
        self.obs[i].reset(e.next_initial);
        Ok(())
    }

    /// The learning-rate schedule at `self.step`, then `updates_per_step` Double-DQN updates
    /// once the replay holds `learning_starts` transitions.
    fn learn(&mut self, batch: &mut Batch) -> Result<()> {
        let cfg = self.cfg;
        if let Some(lr_end) = cfg.dqn.lr_end {
            let f = (self.step as f64 / cfg.train.total_steps.max(1) as f64).min(1.0);
            self.learner.adam.lr = cfg.dqn.lr + (lr_end - cfg.dqn.lr) * f;
        }
        if self.replay.len() >= cfg.dqn.learning_starts.max(cfg.dqn.batch_size) {
            for _ in 0..cfg.dqn.updates_per_step {
                self.replay.sample_into(cfg.dqn.batch_size, &mut self.rng, batch);
                let s = self.learner.update(batch)?;
                self.loss_sum += s.loss;
                self.loss_n += 1;
            }
        }
        Ok(())
    }

    /// What the step from `before` to `self.step` crossed: validation, checkpoint, progress bar.
    fn report(&mut self, before: usize, end: usize, eps: f64, t0: Instant, pb: &indicatif::ProgressBar) -> Result<()> {
        let cfg = self.cfg;
        let now = self.step;
        let crossed = |every: usize| before / every != now / every;
        if crossed(cfg.train.eval_every) {
            let v = self.validate()?;
            let line = format!(
                "step {:>8}  val success {:.3}  mean steps {:5.1}  plane err {:5.1} deg  eps {:.3}  {:.0}s",
                v.step,
                v.success_rate,
                v.mean_steps,
                v.plane_error_deg,
                eps,
                t0.elapsed().as_secs_f64()
            );
            if pb.is_hidden() {
                eprintln!("{line}");
            } else {
                pb.println(line);
            }
            self.write_curves()?;
        }
        if crossed(cfg.train.checkpoint_every) {
            self.checkpoint()?;
        }
        if crossed(cfg.train.num_envs * 10) || self.step >= end {
            pb.set_position(self.step as u64);
            let last = &self.curve.episodes[self.curve.episodes.len().saturating_sub(100)..];
            let (succ, ret) = if last.is_empty() {
                (0.0, 0.0)
            } else {
                let k = last.len() as f64;
                (
                    last.iter().filter(|e| e.success).count() as f64 / k,
                    last.iter().map(|e| e.episode_return).sum::<f64>() / k,
                )
            };
            let val = self
                .curve
                .evals
                .last()
                .map(|v| format!(" val {:.2}/{:.1}", v.success_rate, v.mean_steps));
            pb.set_prefix(format!(
                "succ {succ:.2} ret {ret:+.1} eps {eps:.2}{}",
                val.unwrap_or_default()
            ));
        }
        Ok(())
    }

    /// Move finished n-step transitions of environment `i` into the replay: the oldest one when
    /// `n_step` are pending, all of them (with shorter returns) when the episode ended.
    fn flush_pending(&mut self, i: usize, next_obs: &[f32], terminated: bool, episode_ended: bool) {
        let (n, gamma) = (self.cfg.dqn.n_step, self.cfg.dqn.gamma);
        let q = &mut self.pending[i];
        while q.len() >= n || (episode_ended && !q.is_empty()) {
            let rewards: Vec<f64> = q.iter().map(|p| p.reward).collect();
            let (ret, discount) = n_step_return(&rewards, gamma);
            if let Some(p) = q.pop_front() {
                self.replay.push(
                    &p.obs,
                    p.action as usize,
                    ret as f32,
                    next_obs,
                    terminated,
                    discount as f32,
                );
            }
        }
    }

    /// Greedy policy on the validation episodes; keeps the best weights.
    fn validate(&mut self) -> Result<ValPoint> {
        let outcomes = self.val.run(&mut DqnPolicy::new(&self.learner.online))?;
        let s = EvalSummary::of(&outcomes);
        let v = ValPoint {
            step: self.step,
            success_rate: s.success_rate,
            mean_steps: s.mean_steps,
            plane_error_deg: s.plane_error_deg.mean,
            mean_return: s.mean_return,
        };
        let ts = self.step as u64 * 1_000_000;
        self.log.write_json(
            topics::EPISODE,
            Stamp::new(self.step as u32, ts),
            &serde_json::json!({"phase": "validation", "step": self.step, "summary": s}),
        )?;
        self.log.flush()?;
        self.curve.evals.push(v.clone());
        let w = self.cfg.train.select_steps_weight;
        if self.best.as_ref().is_none_or(|b| v.score(w) > b.score(w)) {
            self.save_weights("best.safetensors", Some(v.clone()))?;
            self.best = Some(v.clone());
        }
        Ok(v)
    }

    fn save_weights(&self, name: &str, val: Option<ValPoint>) -> Result<()> {
        let info = TrainedInfo {
            seed: self.cfg.seed,
            steps: self.step,
            train_seeds: self.cfg.train_seeds.clone(),
            val_seeds: self.cfg.val_seeds.clone(),
            val_success_rate: val.as_ref().map(|v| v.success_rate),
            val_mean_steps: val.as_ref().map(|v| v.mean_steps),
            tool_version: env!("CARGO_PKG_VERSION").into(),
        };
        let ac = AgentConfig::new(&self.cfg.network, &self.cfg.env, &self.priors, info);
        save_agent(&self.learner.online, &ac, &self.opts.out.join(name))
    }

    fn write_curves(&self) -> Result<()> {
        util::write_atomic(
            &self.opts.out.join("curve.json"),
            serde_json::to_string(&self.curve)?.as_bytes(),
        )?;
        plot::learning_curves(&self.curve, &self.opts.out.join("curves.png"))
    }

    /// Write a new `checkpoint/` (`util::checkpoint::write`: the previous one stays whole until
    /// the new one is).
    fn checkpoint(&mut self) -> Result<()> {
        let envs = self
            .venv
            .envs()
            .iter()
            .enumerate()
            .map(|(i, e)| EnvSnapshot {
                volume: e.volume_index(),
                pose: pose_raw(e.pose()),
                t: e.steps(),
                holds: e.holds(),
                initial_level: e.initial_level(),
                rng_word_pos: word_pos(e.rng()),
                obs: self.obs[i].clone(),
                episode_return: self.ep_return[i],
                env_episode: self.env_episode[i],
                pending: self.pending[i].iter().cloned().collect(),
                time_s: e.cardiac_phase().map(|_| e.time_s()),
                blind_px: e.blind_px(),
            })
            .collect();
        let st = CheckpointState {
            step: self.step,
            updates: self.learner.updates,
            episodes: self.episodes,
            rng_word_pos: word_pos(&self.rng),
            envs,
            loss_sum: self.loss_sum,
            loss_n: self.loss_n,
            best: self.best.clone(),
            curve: self.curve.clone(),
            ..CheckpointState::new(self.cfg.clone())
        };
        util::checkpoint::write(&self.opts.out, |dir| {
            self.learner.save(dir)?;
            self.replay.save(&dir.join("replay.safetensors"))?;
            st.write(dir)
        })?;
        self.log.flush()?;
        Ok(())
    }
}
