//! The closed loop of one acquisition (docs/design.md pipeline, spec §6): the robot places the
//! probe, then per frame: grab the image → perceive → features → state (with the agent's
//! priors) → the DQN's greedy action → command the robot, until `K` consecutive holds or `T`
//! actions. The observation is built by the agent's own [`DqnPolicy`] (its history included),
//! exactly as in training and `eval-rl`; the step counter, hold counter and stop rule follow
//! [`crate::mdp::ProbeEnv::step`], so with the ideal robot and labels perception at the agent's
//! image size an episode reproduces `eval-rl`'s.
//!
//! While the robot moves, the previous frame is handed to the log writer thread.
//!
//! **Refused commands.** A command outside the robot's workspace is refused and the probe stays
//! put, so the view — and the greedy action — would repeat until the horizon. The loop therefore
//! skips the refused actions until the probe next moves ([`choose_action`]); this is the only
//! place where it departs from the plain argmax, and `replay --check` applies the same rule.

use super::logger::{FrameLog, LogItem, RunLogger};
use super::perception::Perception;
use super::records::{
    visible_in, EpisodeRecord, FeaturesRecord, GroundTruthSummary, StageTimes, StepRecord, StopReason,
};
use super::robot::{Command, Robot, Workspace};
use super::source::{Frame, ImageSource};
use crate::anatomy::{self, DeviationLevel, FeatureExtractor, Priors, RewardConfig, RewardTerms, ViewFeatures};
use crate::logs::{SampleRecord, SampleSource, Stamp, ViewKind};
use crate::mdp::EnvConfig;
use crate::mdp::State;
use crate::rl::{argmax, DqnPolicy, Policy, QAgent};
use crate::sim::{Action, ProbePose, HOLD, NUM_ACTIONS};
use crate::util;
use anyhow::{Context, Result};
use foxglove::messages::log::Level;
use foxglove::messages::SceneUpdate;
use nalgebra::Vector3;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// What the loop needs from the agent's training: the MDP settings and the priors.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopSettings {
    /// The agent's MDP: step size, horizon `T`, stop rule `K`, features, reward.
    pub env: EnvConfig,
    /// The priors the agent's state was computed with.
    pub priors: Priors,
    /// Whether the renderer draws the special-case difficulties (recorded in the samples).
    pub special_case: bool,
    /// When a hold counts towards the stop rule.
    pub stop_check: StopCheck,
    /// Assume an LV sliver of this many pixels (of a 256 x 256 frame) on views where the RV is
    /// perceived without the LV (`--assume-lv-px`, [`ViewFeatures::assume_lv_sliver`]); `None`:
    /// the paper's state as perceived.
    pub assume_lv_px: Option<f64>,
}

impl LoopSettings {
    /// The perceived features with the loop's assumptions applied (the loop and `replay --check`
    /// both compute the state from these).
    pub fn perceived_features(&self, mut features: ViewFeatures, geom: &crate::sim::SectorGeometry) -> ViewFeatures {
        if let Some(px) = self.assume_lv_px {
            features.assume_lv_sliver(px * geom.area_scale());
        }
        features
    }
}

/// When the agent's holds may end an acquisition.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StopCheck {
    /// The paper's rule: `K` consecutive holds of the agent end the episode, whatever it sees.
    #[default]
    None,
    /// A hold is taken only on a view the loop perceives as acquired (spec §6 success test on
    /// the perceived features); on any other view the loop takes the agent's best move instead,
    /// so the episode can only stop where the segmentation shows an A4C view (or at `T`).
    Perceived,
}

impl StopCheck {
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Perceived => "perceived",
        }
    }

    /// The action the loop takes: the greedy one among those not `masked` (`choose_action`),
    /// unless it is a hold this check refuses on a view with these perceived features; then the
    /// best move instead, and `true`. The loop and `replay --check` both decide through here.
    pub fn choose(
        self,
        q: &[f32],
        masked: &[bool; NUM_ACTIONS],
        reward: &RewardConfig,
        perceived: &ViewFeatures,
    ) -> (Action, bool) {
        let greedy = choose_action(q, masked);
        if !(greedy.is_hold() && self == Self::Perceived && !reward.is_success(perceived)) {
            return (greedy, false);
        }
        let mut no_hold = *masked;
        no_hold[HOLD.0 as usize] = true;
        (choose_action(q, &no_hold), true)
    }
}

/// One episode to run.
#[derive(Debug, Clone)]
pub struct EpisodeSpec {
    pub episode: usize,
    /// `phantom-<seed>` or the volume's name.
    pub volume: String,
    pub phantom_seed: Option<u64>,
    pub initial: ProbePose,
    /// Inward normal of the acoustic window (the workspace's tilt is measured from it).
    pub window_normal: Vector3<f64>,
    /// The reference A4C pose, when known (plane errors).
    pub reference: Option<ProbePose>,
    /// Speckle / artifact seed of the episode (logged).
    pub render_seed: u64,
    /// Scene update written with the episode's first frame (heart, reference plane, probe).
    pub scene: Option<SceneUpdate>,
    /// The start's deviation level as the start was drawn (the agent's label slice, as `eval-rl`
    /// and the start filters classify it), reported per episode; `None`: classified on the
    /// loop's first view. The two can differ near a level's threshold (the loop's frame has
    /// another size), and the paper's stratified mix holds for the first.
    pub start_level: Option<DeviationLevel>,
}

/// Wall clock of a run: UNIX time at the start plus a monotonic offset.
#[derive(Debug, Clone, Copy)]
struct Clock {
    t0: Instant,
    unix0_ns: u64,
}

impl Clock {
    fn new() -> Self {
        let unix0_ns = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        Self {
            t0: Instant::now(),
            unix0_ns,
        }
    }
    fn now_ns(&self) -> u64 {
        self.unix0_ns.saturating_add(self.t0.elapsed().as_nanos() as u64)
    }
}

/// The simulated clock of a beating-heart run: the time of each frame decides the cardiac phase
/// the source renders. Frames come one frame period apart, a robot motion adds its settling time,
/// and with ECG gating a frame waits for the gate. Deterministic: nothing depends on the wall
/// clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimClock {
    /// Time of the next frame (s).
    pub t_s: f64,
    pub frame_period_s: f64,
    /// Settling time of one robot motion (s).
    pub motion_s: f64,
    /// ECG gating: frames are taken only inside this window of each beat.
    pub gate: Option<GateWindow>,
}

/// The part of each beat in which an ECG-gated scanner takes its frames, in fractions of the
/// beat after the R wave (end-diastole): from `start_frac` for `len_frac` (wrapping past the next
/// R wave). A window of length 0 is the R wave itself.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateWindow {
    /// The beat length (s).
    pub beat_s: f64,
    pub start_frac: f64,
    pub len_frac: f64,
}

impl GateWindow {
    /// Frames at end-diastole only (the R wave).
    pub fn end_diastole(beat_s: f64) -> Self {
        Self {
            beat_s,
            start_frac: 0.0,
            len_frac: 0.0,
        }
    }

    /// The frames whose resting-cycle phase lies in `[from_psi, to_psi)` (wrapping past 1) on a
    /// heart beating at `bpm`.
    pub fn phases(bpm: f64, from_psi: f64, to_psi: f64) -> Self {
        let start = crate::volume::cycle::beat_fraction(from_psi, bpm);
        let end = crate::volume::cycle::beat_fraction(to_psi, bpm);
        Self {
            beat_s: 60.0 / bpm,
            start_frac: start,
            len_frac: (end - start).rem_euclid(1.0),
        }
    }

    /// The first time at or after `t_s` inside the window.
    fn next_open(&self, t_s: f64) -> f64 {
        let beat = self.beat_s;
        if self.len_frac == 0.0 && self.start_frac == 0.0 {
            // the next R wave (a frame already at one is taken at once)
            return (t_s / beat - 1e-9).ceil().max(0.0) * beat;
        }
        let x = t_s / beat - self.start_frac;
        let into = x - x.floor();
        if into < self.len_frac {
            t_s
        } else {
            (x - 1e-9).ceil() * beat + self.start_frac * beat
        }
    }
}

impl SimClock {
    /// The time of the frame about to be grabbed; the clock moves on by a frame period.
    fn next_frame(&mut self) -> f64 {
        if let Some(g) = &self.gate {
            self.t_s = g.next_open(self.t_s);
        }
        let now = self.t_s;
        self.t_s += self.frame_period_s;
        now
    }
}

#[cfg(test)]
mod clock_tests {
    use super::*;

    #[test]
    fn gate_windows_take_frames_inside_only() {
        let ed = GateWindow::end_diastole(1.0);
        assert_eq!(ed.next_open(0.0), 0.0);
        assert_eq!(ed.next_open(0.2), 1.0);
        assert_eq!(ed.next_open(2.0), 2.0);
        let w = GateWindow {
            beat_s: 1.0,
            start_frac: 0.9,
            len_frac: 0.2,
        };
        assert_eq!(w.next_open(0.95), 0.95);
        assert_eq!(w.next_open(1.05), 1.05);
        assert!((w.next_open(1.2) - 1.9).abs() < 1e-12);
        assert!((w.next_open(0.5) - 0.9).abs() < 1e-12);
        // every frame of a 30 Hz clock lands in the window, and the window's frames all come
        let mut c = SimClock {
            t_s: 0.31,
            frame_period_s: 1.0 / 30.0,
            motion_s: 0.0,
            gate: Some(GateWindow::phases(72.0, 0.9, 0.05)),
        };
        let g = c.gate.unwrap();
        let mut n = 0;
        while c.t_s < 10.0 {
            let t = c.next_frame();
            let psi = crate::volume::cycle::phase_at(t, 72.0);
            assert!(!(0.05 + 1e-9..0.9 - 1e-9).contains(&psi), "frame at psi {psi}");
            n += 1;
        }
        // 12 beats, each window open for len_frac of a beat: 30 Hz frames, one more or less per beat
        let expected = (10.0 - 0.31) * g.len_frac * 30.0;
        assert!((n as f64 - expected).abs() <= 13.0, "{n} frames, {expected} expected");
    }
}

/// One perceived frame.
struct View {
    frame: Frame,
    class_map: Vec<u8>,
    instances: Vec<(usize, f32, [f32; 4])>,
    features: ViewFeatures,
    terms: RewardTerms,
    state: State,
    ground_truth: Option<ViewFeatures>,
    pose: ProbePose,
    times: StageTimes,
}

/// The greedy action among those not `masked` (first on ties, as [`argmax`]); hold when every
/// action is masked. The robot never refuses a hold; only [`StopCheck::Perceived`] masks it.
pub(super) fn choose_action(q: &[f32], masked: &[bool; NUM_ACTIONS]) -> Action {
    if !masked.iter().any(|&m| m) {
        return Action(argmax(q) as u8);
    }
    let mut best: Option<(usize, f32)> = None;
    for (i, &v) in q.iter().enumerate() {
        if masked.get(i).copied().unwrap_or(false) {
            continue;
        }
        if best.is_none_or(|(_, b)| v > b) {
            best = Some((i, v));
        }
    }
    best.map(|(i, _)| Action(i as u8)).unwrap_or(HOLD)
}

/// What the loop decided on one frame (logged on `/rl/step`).
struct Decision {
    step: usize,
    holds: usize,
    action: Option<Action>,
    q_values: Vec<f32>,
    refused: Option<String>,
    /// The agent's greedy action was a hold that [`StopCheck`] refused.
    hold_vetoed: bool,
    stop: Option<StopReason>,
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Totals over the frames the loop ran.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LoopTotals {
    pub frames: usize,
    /// Sum of the stage times.
    pub stages: StageTimes,
    /// Wall time of the episodes (s).
    pub episode_secs: f64,
}

/// The closed loop: robot, image source, perception and the agent.
pub struct ClosedLoop<'a, R: Robot, S: ImageSource> {
    pub robot: R,
    pub source: S,
    perception: Box<dyn Perception + 'a>,
    policy: DqnPolicy<'a>,
    settings: LoopSettings,
    extractor: FeatureExtractor,
    logger: Option<RunLogger>,
    clock: Clock,
    /// The simulated clock of a beating heart (none: the heart is still).
    sim_clock: Option<SimClock>,
    next_frame: u32,
    totals: LoopTotals,
}

impl<'a, R: Robot, S: ImageSource> ClosedLoop<'a, R, S> {
    /// A loop over `robot`, `source` and `perception`, acting with `agent` (settings from its
    /// config); `logger` receives every frame and episode when given.
    pub fn new(
        robot: R,
        source: S,
        perception: Box<dyn Perception + 'a>,
        agent: &'a QAgent,
        settings: LoopSettings,
        logger: Option<RunLogger>,
    ) -> Result<Self> {
        settings.env.validate().context("the agent's MDP settings")?;
        settings.priors.validate().context("the agent's priors")?;
        let extractor = FeatureExtractor::new(&source.geometry(), &settings.env.features)?;
        Ok(Self {
            robot,
            source,
            perception,
            policy: DqnPolicy::new(agent),
            settings,
            extractor,
            logger,
            clock: Clock::new(),
            sim_clock: None,
            next_frame: 0,
            totals: LoopTotals::default(),
        })
    }

    /// Run the next episode on this simulated clock (a beating heart; `None`: still).
    pub fn set_sim_clock(&mut self, clock: Option<SimClock>) {
        self.sim_clock = clock;
    }

    pub fn settings(&self) -> &LoopSettings {
        &self.settings
    }

    pub fn perception(&self) -> &dyn Perception {
        &*self.perception
    }

    /// Totals over every frame so far.
    pub fn totals(&self) -> LoopTotals {
        self.totals
    }

    /// Log a line on `/log` (and nothing when there is no log).
    pub fn log_line(&mut self, level: Level, msg: String) -> Result<()> {
        let stamp = Stamp::new(self.next_frame, self.clock.now_ns());
        match &mut self.logger {
            Some(l) => l.send(LogItem::Line(stamp, level, msg)),
            None => Ok(()),
        }
    }

    /// Finish the run log (writes what is queued, closes the file).
    pub fn finish_log(&mut self) -> Result<Option<super::logger::LogStats>> {
        match self.logger.take() {
            Some(l) => Ok(Some(l.finish()?)),
            None => Ok(None),
        }
    }

    /// Grab, perceive and evaluate the view at `pose`.
    fn look(&mut self, pose: ProbePose) -> Result<View> {
        let mut times = StageTimes::default();
        let t = Instant::now();
        if let Some(c) = &mut self.sim_clock {
            let at = c.next_frame();
            self.source.set_time(at);
        }
        let frame = self.source.grab(&pose)?;
        times.image_ms = ms_since(t);
        let t = Instant::now();
        let percept = self.perception.perceive(&frame)?;
        times.perception_ms = ms_since(t);
        let t = Instant::now();
        let features = percept.features(&mut self.extractor)?;
        let features = self.settings.perceived_features(features, self.extractor.geometry());
        let terms = anatomy::reward(&features, &self.settings.priors, &self.settings.env.reward);
        let state = anatomy::state_with_s_position(&features, terms.s_position);
        let ground_truth = match &frame.labels {
            Some(l) => Some(self.extractor.from_class_map(l)?),
            None => None,
        };
        times.policy_ms = ms_since(t);
        let instances = percept
            .instances
            .iter()
            .map(|i| (i.class_id, i.score, i.box_xyxy_px))
            .collect();
        Ok(View {
            frame,
            class_map: percept.class_map,
            instances,
            features,
            terms,
            state,
            ground_truth,
            pose,
            times,
        })
    }

    /// Hand `view` (its buffers are moved out) to the log writer as the next frame.
    fn log_view(&mut self, view: &mut View, spec: &EpisodeSpec, d: Decision, t_ep: Instant) -> Result<()> {
        let Decision {
            step,
            holds,
            action,
            q_values,
            refused,
            hold_vetoed,
            stop,
        } = d;
        let index = self.next_frame;
        self.next_frame += 1;
        self.totals.frames += 1;
        self.totals.stages.add(&view.times);
        if self.logger.is_none() {
            return Ok(());
        }
        let t = Instant::now();
        let stamp = Stamp::new(index, self.clock.now_ns());
        let reward_cfg = &self.settings.env.reward;
        let gt = view.ground_truth.as_ref().map(|g| GroundTruthSummary {
            visible: visible_in(g),
            phi_all: g.phi_all_rad,
            success: reward_cfg.is_success(g),
        });
        let mut features = FeaturesRecord::new(
            spec.episode,
            step,
            self.perception.kind().name(),
            &view.features,
            &view.terms,
            gt,
        );
        features.cardiac_phase = view.frame.cardiac_phase;
        let pose = view.pose;
        let r = spec.reference.as_ref();
        let sample = SampleRecord {
            index,
            phantom_seed: spec.phantom_seed,
            volume: spec.volume.clone(),
            view: ViewKind::Acquired,
            pose_mm_xyzw: pose.to_array(),
            angle_from_reference_deg: r.map(|r| pose.angle_to(r).to_degrees()).unwrap_or(0.0),
            plane_angle_from_reference_deg: r.map(|r| pose.plane_angle_to(r).to_degrees()).unwrap_or(0.0),
            in_plane_angle_from_reference_deg: r.map(|r| pose.in_plane_angle_to(r).to_degrees()).unwrap_or(0.0),
            render_seed: spec.render_seed,
            special_case: self.settings.special_case,
            artifacts: view
                .frame
                .artifacts
                .as_ref()
                .and_then(|a| serde_json::to_value(a).ok())
                .unwrap_or_else(|| serde_json::json!({})),
            visible: view.ground_truth.as_ref().map(visible_in).unwrap_or_default(),
            source: Some(SampleSource {
                command: Some("acquire".into()),
                episode: u32::try_from(spec.episode).ok(),
                step: u32::try_from(step).ok(),
                perception: Some(self.perception.kind().name().into()),
                ..Default::default()
            }),
            cardiac_phase: view.frame.cardiac_phase,
        };
        let step_rec = StepRecord {
            episode: spec.episode,
            step,
            frame: index,
            action: action.map(|a| a.0),
            action_label: action.map(|a| a.label().to_string()),
            q_values,
            reward: view.terms.total,
            epsilon: 0.0,
            state: view.state.to_vec(),
            holds,
            refused,
            hold_vetoed,
            stop,
            t_s: t_ep.elapsed().as_secs_f64(),
            pose_mm_xyzw: pose.to_array(),
            timing: view.times,
        };
        let geometry = view.frame.geometry;
        let scene = if step == 0 {
            spec.scene.clone()
        } else {
            Some(super::scene::frame_scene(stamp.log_time_ns))
        };
        let item = FrameLog {
            stamp,
            geometry,
            image: std::mem::take(&mut view.frame.image),
            labels: view.frame.labels.take(),
            class_map: std::mem::take(&mut view.class_map),
            instances: std::mem::take(&mut view.instances),
            pose,
            features,
            step: step_rec,
            sample,
            scene,
        };
        if let Some(logger) = &mut self.logger {
            logger.send(LogItem::Frame(Box::new(item)))?;
        }
        let log_ms = ms_since(t);
        self.totals.stages.log_ms += log_ms;
        Ok(())
    }

    /// Run one episode until the stop rule, the horizon or Ctrl-C (`Ok(None)`: interrupted, the
    /// frames so far are logged but the episode has no record).
    pub fn run_episode(&mut self, spec: &EpisodeSpec) -> Result<Option<EpisodeRecord>> {
        let env = self.settings.env;
        let t_ep = Instant::now();
        let sim_start_s = self.sim_clock.map(|c| c.t_s);
        let first_frame = self.next_frame;
        let workspace = Workspace::at(&spec.initial, spec.window_normal);
        let placed = self.robot.start(&spec.initial, &workspace)?;
        let mut view = self.look(placed)?;
        let initial_features = view.ground_truth.unwrap_or(view.features);
        let deviation_level = spec
            .start_level
            .unwrap_or_else(|| env.reward.deviation_level(&initial_features));
        let initial_plane_error_deg = spec.reference.map(|r| placed.plane_angle_to(&r).to_degrees());
        self.policy.begin(view.state);
        let mut setpoint = placed;
        let (mut t, mut holds, mut refused_count, mut ret) = (0usize, 0usize, 0usize, 0.0f64);
        // Actions the robot refused since its last motion: the view has not changed, so the
        // greedy policy would ask again forever; they are skipped until the probe moves.
        let mut masked = [false; NUM_ACTIONS];
        let stop = loop {
            if util::interrupted() {
                let msg = format!("interrupted in episode {} after {t} steps", spec.episode);
                let d = Decision {
                    step: t,
                    holds,
                    action: None,
                    q_values: Vec::new(),
                    refused: None,
                    hold_vetoed: false,
                    stop: None,
                };
                self.log_view(&mut view, spec, d, t_ep)?;
                self.log_line(Level::Warning, msg)?;
                return Ok(None);
            }
            let t_policy = Instant::now();
            let q = self.policy.q_values()?;
            if let Some(i) = q.iter().position(|v| !v.is_finite()) {
                anyhow::bail!(
                    "episode {} step {t}: the agent's Q-value of action {i} is {} (state {:?}); not acting on it",
                    spec.episode,
                    q[i],
                    view.state
                );
            }
            let (action, hold_vetoed) = self
                .settings
                .stop_check
                .choose(&q, &masked, &env.reward, &view.features);
            view.times.policy_ms += ms_since(t_policy);
            let refused = match action.is_hold() {
                true => None,
                false => self.command(action, &mut setpoint, &mut masked, spec, t)?,
            };
            refused_count += refused.is_some() as usize;
            // The robot moves while the frame goes to the log.
            let d = Decision {
                step: t,
                holds,
                action: Some(action),
                q_values: q,
                refused,
                hold_vetoed,
                stop: None,
            };
            self.log_view(&mut view, spec, d, t_ep)?;
            t += 1;
            holds = if action.is_hold() { holds + 1 } else { 0 };
            let t_robot = Instant::now();
            self.robot.wait_settled()?;
            let pose = self.robot.read_pose()?;
            let robot_ms = ms_since(t_robot);
            view = self.look(pose)?;
            view.times.robot_ms = robot_ms;
            ret += view.terms.total;
            self.policy.observe(action, view.state);
            if holds >= env.stop_holds {
                break StopReason::Holds;
            }
            if t >= env.horizon {
                break StopReason::Horizon;
            }
        };
        let q = self.policy.q_values()?;
        let final_pose = view.pose;
        let final_gt = view.ground_truth;
        let final_features = view.features;
        let d = Decision {
            step: t,
            holds,
            action: None,
            q_values: q,
            refused: None,
            hold_vetoed: false,
            stop: Some(stop),
        };
        self.log_view(&mut view, spec, d, t_ep)?;
        let time_s = t_ep.elapsed().as_secs_f64();
        self.totals.episode_secs += time_s;
        let end = EpisodeEnd {
            steps: t,
            stop,
            time_s,
            refused: refused_count,
            episode_return: ret,
            first_frame,
            deviation_level,
            initial_plane_error_deg,
            placed,
            final_pose,
            final_gt,
            final_features,
            sim_time_s: sim_start_s.zip(self.sim_clock).map(|(t0, c)| c.t_s - t0),
        };
        let rec = end.record(spec, &env.reward);
        let stamp = Stamp::new(self.next_frame.saturating_sub(1), self.clock.now_ns());
        if let Some(l) = &mut self.logger {
            l.send(LogItem::Episode(stamp, Box::new(rec.clone())))?;
        }
        Ok(Some(rec))
    }

    /// Send `action` to the robot from `setpoint`: on acceptance the setpoint moves (and the
    /// simulated clock by the motion time) and the mask of refused actions clears; on refusal
    /// the action is masked until the probe moves, a warning goes to the log, and the reason is
    /// returned.
    fn command(
        &mut self,
        action: Action,
        setpoint: &mut ProbePose,
        masked: &mut [bool; NUM_ACTIONS],
        spec: &EpisodeSpec,
        t: usize,
    ) -> Result<Option<String>> {
        let target = setpoint.apply(action, self.settings.env.delta_rad());
        match self.robot.set_pose(&target)? {
            Command::Accepted => {
                *setpoint = target;
                *masked = [false; NUM_ACTIONS];
                if let Some(c) = &mut self.sim_clock {
                    c.t_s += c.motion_s;
                }
                Ok(None)
            }
            Command::Refused(r) => {
                masked[action.0 as usize] = true;
                self.log_line(
                    Level::Warning,
                    format!(
                        "episode {} step {t}: {} refused: {}",
                        spec.episode,
                        action.label(),
                        r.reason
                    ),
                )?;
                Ok(Some(r.reason))
            }
        }
    }
}

/// How an episode ended, gathered by `run_episode` for its [`EpisodeRecord`].
struct EpisodeEnd {
    steps: usize,
    stop: StopReason,
    time_s: f64,
    refused: usize,
    episode_return: f64,
    first_frame: u32,
    deviation_level: DeviationLevel,
    initial_plane_error_deg: Option<f64>,
    placed: ProbePose,
    final_pose: ProbePose,
    final_gt: Option<ViewFeatures>,
    final_features: ViewFeatures,
    sim_time_s: Option<f64>,
}

impl EpisodeEnd {
    /// The episode's record: success by the ground-truth features where the source has them,
    /// else by the perceived ones; plane errors against the reference where there is one.
    fn record(&self, spec: &EpisodeSpec, reward: &RewardConfig) -> EpisodeRecord {
        let perceived_success = reward.is_success(&self.final_features);
        let frames = self.steps + 1;
        EpisodeRecord {
            episode: spec.episode,
            volume: spec.volume.clone(),
            phantom_seed: spec.phantom_seed,
            deviation_level: self.deviation_level,
            success: self
                .final_gt
                .as_ref()
                .map(|g| reward.is_success(g))
                .unwrap_or(perceived_success),
            perceived_success,
            ground_truth: self.final_gt.is_some(),
            steps: self.steps,
            frames,
            stop: self.stop,
            time_s: self.time_s,
            loop_hz: frames as f64 / self.time_s.max(1e-9),
            plane_error_deg: spec.reference.map(|r| self.final_pose.plane_angle_to(&r).to_degrees()),
            in_plane_error_deg: spec
                .reference
                .map(|r| self.final_pose.in_plane_angle_to(&r).to_degrees()),
            initial_plane_error_deg: self.initial_plane_error_deg,
            refused: self.refused,
            episode_return: self.episode_return,
            first_frame: self.first_frame,
            initial_pose_mm_xyzw: self.placed.to_array(),
            final_pose_mm_xyzw: self.final_pose.to_array(),
            render_seed: spec.render_seed,
            sim_time_s: self.sim_time_s,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn masked_actions_are_skipped_and_hold_remains() {
        let q = [0.1, 0.9, 0.5, 0.5, 0.0, 0.0, 0.2];
        assert_eq!(choose_action(&q, &[false; NUM_ACTIONS]), Action(1));
        let mut m = [false; NUM_ACTIONS];
        m[1] = true;
        assert_eq!(choose_action(&q, &m), Action(2), "first of the ties");
        let all_moves = [true, true, true, true, true, true, false];
        assert_eq!(choose_action(&q, &all_moves), HOLD);
    }
}
