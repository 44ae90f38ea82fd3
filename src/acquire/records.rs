//! The JSON records of an acquisition run (`/rl/step`, `/anatomy/features`, `/episode`), shared
//! by the writer ([`super::ClosedLoop`]) and the reader ([`super::replay`]).

use crate::anatomy::{a4c, Entity, RewardTerms, ViewFeatures};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Wall time of the stages of one loop iteration (ms).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimes {
    /// Waiting for the robot to settle and reading its pose.
    pub robot_ms: f64,
    /// Grabbing (rendering) the frame.
    pub image_ms: f64,
    /// Segmentation (or the label lookup).
    pub perception_ms: f64,
    /// Features, state, Q-values and the action.
    pub policy_ms: f64,
    /// Handing the frame to the log writer.
    pub log_ms: f64,
}

impl StageTimes {
    pub fn total_ms(&self) -> f64 {
        self.robot_ms + self.image_ms + self.perception_ms + self.policy_ms + self.log_ms
    }
    pub fn add(&mut self, o: &StageTimes) {
        self.robot_ms += o.robot_ms;
        self.image_ms += o.image_ms;
        self.perception_ms += o.perception_ms;
        self.policy_ms += o.policy_ms;
        self.log_ms += o.log_ms;
    }
    pub fn scaled(&self, k: f64) -> StageTimes {
        StageTimes {
            robot_ms: self.robot_ms * k,
            image_ms: self.image_ms * k,
            perception_ms: self.perception_ms * k,
            policy_ms: self.policy_ms * k,
            log_ms: self.log_ms * k,
        }
    }
}

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StopReason {
    /// `K` consecutive holds (the stop rule).
    Holds,
    /// The horizon `T`.
    Horizon,
}

/// `/rl/step`: one frame of the loop: the Q-values computed on it and the action chosen from it
/// (`None` on the last frame of an episode, which only shows the view at the stop). `None` fields
/// are absent from the JSON (the Foxglove viewer accepts no `null` in a schema).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    pub episode: usize,
    /// Actions taken before this frame in the episode (0 on the first frame).
    pub step: usize,
    /// Global frame index (= the MCAP sequence of the frame's messages).
    pub frame: u32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<u8>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_label: Option<String>,
    pub q_values: Vec<f32>,
    /// Reward of this frame's view (spec §5), i.e. of the action that led here.
    pub reward: f64,
    /// Always 0: the policy acts greedily.
    pub epsilon: f64,
    /// The 7-value state of this frame (spec §5).
    pub state: Vec<f32>,
    /// Consecutive holds before this frame.
    pub holds: usize,
    /// The robot refused the command of this frame's action (workspace), with its reason.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refused: Option<String>,
    /// The agent's greedy action was a hold on a view perceived as not acquired, refused by
    /// `--stop-check perceived`: `action` is its best move instead.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub hold_vetoed: bool,
    /// Set on the last frame of an episode.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stop: Option<StopReason>,
    /// Seconds since the episode started.
    pub t_s: f64,
    /// Measured probe pose `[x, y, z (mm), qx, qy, qz, qw]`.
    pub pose_mm_xyzw: [f64; 7],
    pub timing: StageTimes,
}

/// Ground truth of a frame (simulation only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruthSummary {
    /// Visible entities of `c_in` in the label slice.
    pub visible: Vec<String>,
    pub phi_all: f64,
    /// spec §6 success test on the label slice.
    pub success: bool,
}

/// `/anatomy/features`: the features of the perceived view (spec §3) and its reward terms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeaturesRecord {
    pub episode: usize,
    pub step: usize,
    /// `labels` or `seg`.
    pub source: String,
    /// Pixel count per entity.
    pub areas: BTreeMap<String, u64>,
    pub visible: Vec<String>,
    /// `S_c / S_LV` per entity (0 when LV is not visible).
    pub alphas: BTreeMap<String, f64>,
    /// Mean polar angle per visible entity (rad).
    pub theta: BTreeMap<String, f64>,
    /// Mean normalised radius per visible entity.
    pub r: BTreeMap<String, f64>,
    /// Pair offsets of `P_tar` (rad), `None` when undefined (absent from the JSON; files written
    /// before had `null`).
    #[serde(serialize_with = "defined_entries")]
    pub dtheta: BTreeMap<String, Option<f64>>,
    #[serde(serialize_with = "defined_entries")]
    pub dr: BTreeMap<String, Option<f64>>,
    pub phi_all: f64,
    pub s_position: f64,
    pub reward: RewardTerms,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground_truth: Option<GroundTruthSummary>,
    /// Cardiac phase of the frame (resting cycle, 0 = end-diastole) on a beating heart.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cardiac_phase: Option<f64>,
    /// The LV was not perceived and an LV sliver was assumed (`--assume-lv-px`): its area is
    /// the assumed one and it has no position.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub lv_assumed: bool,
}

/// A map of optional values written with its defined entries only.
fn defined_entries<S: serde::Serializer>(m: &BTreeMap<String, Option<f64>>, s: S) -> Result<S::Ok, S::Error> {
    s.collect_map(m.iter().filter_map(|(k, v)| v.map(|v| (k, v))))
}

impl FeaturesRecord {
    pub fn new(
        episode: usize,
        step: usize,
        source: &str,
        f: &ViewFeatures,
        terms: &RewardTerms,
        ground_truth: Option<GroundTruthSummary>,
    ) -> Self {
        let mut r = Self {
            episode,
            step,
            source: source.to_string(),
            areas: BTreeMap::new(),
            visible: visible_in(f),
            alphas: BTreeMap::new(),
            theta: BTreeMap::new(),
            r: BTreeMap::new(),
            dtheta: BTreeMap::new(),
            dr: BTreeMap::new(),
            phi_all: f.phi_all_rad,
            s_position: terms.s_position,
            reward: *terms,
            ground_truth,
            cardiac_phase: None,
            lv_assumed: f.lv_assumed,
        };
        for e in Entity::ALL {
            let ef = f.entity(e);
            r.areas.insert(e.name().into(), ef.area_px);
            r.alphas.insert(e.name().into(), ef.alpha);
            let position_unknown = f.lv_assumed && e == Entity::LV;
            if ef.visible && !position_unknown {
                r.theta.insert(e.name().into(), ef.theta_rad);
                r.r.insert(e.name().into(), ef.r_norm);
            }
        }
        for p in &f.pairs {
            let key = a4c::pair_key((p.first, p.second));
            r.dtheta.insert(key.clone(), p.dtheta_rad);
            r.dr.insert(key, p.dr_norm);
        }
        r
    }
}

/// Names of the visible entities of `c_in`.
pub(super) fn visible_in(f: &ViewFeatures) -> Vec<String> {
    a4c::C_IN
        .iter()
        .filter(|&&e| f.is_visible(e))
        .map(|e| e.name().to_string())
        .collect()
}

/// `/episode`: the summary of one finished episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub episode: usize,
    /// `phantom-<seed>` or the volume's file name.
    pub volume: String,
    /// A decimal string in JSON, absent for a loaded volume ([`crate::logs::u64_string`]).
    #[serde(
        default,
        with = "crate::logs::opt_u64_string",
        skip_serializing_if = "Option::is_none"
    )]
    pub phantom_seed: Option<u64>,
    /// Deviation level of the initial view (ground truth when known, else perceived).
    pub deviation_level: crate::anatomy::DeviationLevel,
    /// spec §6 success at the stop, on the ground truth when known, else as perceived.
    pub success: bool,
    /// The same test on the perceived view.
    pub perceived_success: bool,
    /// Whether `success` and `deviation_level` come from the ground truth.
    pub ground_truth: bool,
    /// Actions taken, the final holds included.
    pub steps: usize,
    /// Frames perceived (`steps + 1`).
    pub frames: usize,
    pub stop: StopReason,
    /// Wall time from placing the probe to the stop.
    pub time_s: f64,
    /// Frames per second of this episode's loop.
    pub loop_hz: f64,
    /// Angle between the final and the reference image planes (deg; simulation; absent without
    /// a reference pose).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plane_error_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub in_plane_error_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_plane_error_deg: Option<f64>,
    /// Commands the robot refused (workspace).
    pub refused: usize,
    pub episode_return: f64,
    /// First frame of the episode (global frame index).
    pub first_frame: u32,
    pub initial_pose_mm_xyzw: [f64; 7],
    pub final_pose_mm_xyzw: [f64; 7],
    /// Any u64: a decimal string in JSON ([`crate::logs::u64_string`]), numbers of older files read too.
    #[serde(with = "crate::logs::u64_string")]
    pub render_seed: u64,
    /// Acquisition time on the simulated clock of a beating-heart run (frame periods, robot
    /// motions, gating waits), in s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sim_time_s: Option<f64>,
}
