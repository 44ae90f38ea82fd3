//! Reading an acquisition run back: the episode and step records, the frames (image, ground
//! truth, perceived outlines) streamed in file order, and the re-check that runs perception and
//! the policy again on the logged frames and compares the actions. A file cut short yields its
//! whole chunks (see [`crate::logs::McapScan`]); [`RunLog::truncation`] says how much came back.

use super::closed_loop::{LoopSettings, StopCheck};
use super::logger::CLASS_KEY;
use super::perception::{Perception, PerceptionKind};
use super::records::{EpisodeRecord, FeaturesRecord, StageTimes, StepRecord};
use super::source::Frame;
use super::summary::AcquireSummary;
use crate::anatomy::{self, FeatureExtractor};
use crate::logs::polygon::Polygon;
use crate::logs::{topics, McapScan, RawMessage, ScanItem, Truncation, UsviewMetadata};
use crate::rl::{AgentConfig, DqnPolicy, Policy, QAgent};
use crate::sim::{Action, SectorGeometry, NUM_ACTIONS};
use anyhow::{anyhow, bail, Context, Result};
use foxglove::Decode;
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};

/// One logged frame, assembled from its messages.
#[derive(Debug, Clone)]
pub struct RunFrame {
    pub index: u32,
    pub geometry: SectorGeometry,
    /// `/us/image`, row-major mono8.
    pub image: Vec<u8>,
    /// `/us/labels`, the ground-truth class map, when logged.
    pub labels: Option<Vec<u8>>,
    /// `/seg/annotations`: the perceived outlines `(class id, polygon)`.
    pub outlines: Vec<(usize, Polygon)>,
    pub features: Option<FeaturesRecord>,
    pub step: StepRecord,
}

impl RunFrame {
    /// The frame as an image source gave it.
    pub fn to_frame(&self) -> Frame {
        Frame {
            geometry: self.geometry,
            image: self.image.clone(),
            labels: self.labels.clone(),
            artifacts: None,
            cardiac_phase: None,
        }
    }
}

/// Everything but the pixels of a run.
#[derive(Debug, Clone)]
pub struct RunLog {
    pub path: String,
    pub meta: UsviewMetadata,
    /// Finished episodes (`/episode`).
    pub episodes: Vec<EpisodeRecord>,
    /// Every `/rl/step` record, in order.
    pub steps: Vec<StepRecord>,
    /// `/log` lines (refused commands, interruptions).
    pub log_lines: Vec<String>,
    /// Set when the file was cut short or damaged.
    pub truncation: Option<Truncation>,
    /// Messages read.
    pub messages: u64,
    /// Whole frames read.
    pub frames: u64,
}

impl RunLog {
    fn config(&self, key: &str) -> Option<&serde_json::Value> {
        self.meta.config.get(key).filter(|v| !v.is_null())
    }

    /// The perception the run used.
    pub fn perception(&self) -> Option<PerceptionKind> {
        self.config("perception")
            .and_then(|v| serde_json::from_value(v.clone()).ok())
    }

    /// The agent weights the run used.
    pub fn weights(&self) -> Option<PathBuf> {
        self.config("weights").and_then(|v| v.as_str()).map(PathBuf::from)
    }

    /// The segmenter weights the run used (seg perception).
    pub fn seg_weights(&self) -> Option<PathBuf> {
        self.config("seg_weights").and_then(|v| v.as_str()).map(PathBuf::from)
    }

    /// The segmenter precision the run used (`args.precision`; absent in runs before it existed).
    pub fn seg_precision(&self) -> Option<crate::seg::Precision> {
        use clap::ValueEnum;
        let s = self.config("args")?.get("precision")?.as_str()?;
        crate::seg::Precision::from_str(s, true).ok()
    }

    /// The path `--precision auto` ran the segmenter in (`seg_auto_path`; absent before session
    /// 39 and at other precisions).
    pub fn seg_auto_path(&self) -> Option<String> {
        self.config("seg_auto_path")?.as_str().map(String::from)
    }

    /// The segmenter confidence threshold the run used (`args.seg_conf`; 0.25 before it existed).
    pub fn seg_conf(&self) -> f64 {
        self.config("args")
            .and_then(|a| a.get("seg_conf")?.as_f64())
            .unwrap_or(crate::seg::NmsConfig::predict().conf_threshold)
    }

    /// The stop check the run used (`args.stop_check`; `none` in runs before it existed).
    pub fn stop_check(&self) -> StopCheck {
        self.config("args")
            .and_then(|a| a.get("stop_check").cloned())
            .and_then(|v| serde_json::from_value(v).ok())
            .unwrap_or_default()
    }

    /// The LV sliver the run assumed (`args.assume_lv_px`, 0 = none; none in runs before it
    /// existed).
    pub fn assume_lv_px(&self) -> Option<f64> {
        self.config("args")?
            .get("assume_lv_px")?
            .as_f64()
            .filter(|&px| px > 0.0)
    }

    /// The agent's config as logged (MDP settings and priors).
    pub fn agent_config(&self) -> Option<AgentConfig> {
        self.config("agent")
            .and_then(|v| serde_json::from_value(v.clone()).ok())
    }

    /// The results table of the finished episodes; stage times are the per-frame means of the
    /// step records (the log hand-off is not recorded per frame).
    pub fn summary(&self) -> AcquireSummary {
        let frame_ms = (!self.steps.is_empty()).then(|| {
            let mut t = StageTimes::default();
            for s in &self.steps {
                t.add(&s.timing);
            }
            t.scaled(1.0 / self.steps.len() as f64)
        });
        AcquireSummary::of(&self.episodes, frame_ms)
    }

    /// Episodes with step records but no `/episode` record (cut short or interrupted), with
    /// their frame counts.
    pub fn incomplete_episodes(&self) -> Vec<(usize, usize)> {
        let mut frames: BTreeMap<usize, usize> = BTreeMap::new();
        for s in &self.steps {
            *frames.entry(s.episode).or_default() += 1;
        }
        frames
            .into_iter()
            .filter(|(e, _)| !self.episodes.iter().any(|r| r.episode == *e))
            .collect()
    }

    /// The steps of episode `e`, in order.
    pub fn episode_steps(&self, e: usize) -> Vec<&StepRecord> {
        self.steps.iter().filter(|s| s.episode == e).collect()
    }
}

#[derive(Default)]
struct Partial {
    index: u32,
    image: Option<Vec<u8>>,
    labels: Option<Vec<u8>>,
    outlines: Vec<(usize, Polygon)>,
    features: Option<FeaturesRecord>,
    step: Option<StepRecord>,
}

fn bad(path: &str, m: &RawMessage, msg: String) -> anyhow::Error {
    anyhow!("{path}: frame {}, topic {}: {msg}", m.sequence, m.topic)
}

/// [`bad`] keeping the decoder's error `e` as the source.
fn undecodable(path: &str, m: &RawMessage, what: &str, e: impl Into<anyhow::Error>) -> anyhow::Error {
    e.into()
        .context(format!("{path}: frame {}, topic {}: {what}", m.sequence, m.topic))
}

fn decode_mono8(path: &str, m: &RawMessage, g: &SectorGeometry) -> Result<Vec<u8>> {
    let img = foxglove::messages::RawImage::decode(&m.data[..])
        .map_err(|e| undecodable(path, m, "not a foxglove.RawImage", e))?;
    let (w, h, step) = (img.width as usize, img.height as usize, img.step as usize);
    if (w, h) != (g.width, g.height) || step < w || img.data.len() < step * h.saturating_sub(1) + w {
        return Err(bad(
            path,
            m,
            format!("{w}x{h} image (step {step}) in a {}x{} run", g.width, g.height),
        ));
    }
    Ok((0..h)
        .flat_map(|r| img.data[r * step..r * step + w].iter().copied())
        .collect())
}

fn decode_outlines(path: &str, m: &RawMessage) -> Result<Vec<(usize, Polygon)>> {
    let ann = foxglove::messages::ImageAnnotations::decode(&m.data[..])
        .map_err(|e| undecodable(path, m, "not a foxglove.ImageAnnotations", e))?;
    Ok(ann
        .points
        .iter()
        .filter_map(|p| {
            let class = p
                .metadata
                .iter()
                .find(|kv| kv.key == CLASS_KEY)?
                .value
                .parse::<usize>()
                .ok()?;
            Some((class, p.points.iter().map(|q| (q.x, q.y)).collect()))
        })
        .collect())
}

/// Read the run at `path`, calling `on_frame` for every whole frame in file order.
pub fn scan_run(path: &Path, mut on_frame: impl FnMut(RunFrame) -> Result<()>) -> Result<RunLog> {
    let mut scan = McapScan::open(path)?;
    let ps = scan.path().to_string();
    let mut pending = VecDeque::new();
    let meta = loop {
        match scan.next_item()? {
            Some(ScanItem::Metadata(m)) if m.name == topics::METADATA_NAME => {
                break UsviewMetadata::from_record(&ps, &m)?;
            }
            Some(ScanItem::Message(msg)) => pending.push_back(msg),
            Some(ScanItem::Metadata(_)) => {}
            None => bail!("{ps}: no `usview` metadata record (not a usview file, or cut before it)"),
        }
    };
    if meta.command != "acquire" {
        bail!("{ps}: written by `usview {}`, not by `usview acquire`", meta.command);
    }
    let g = meta.geometry;
    let mut log = RunLog {
        path: ps.clone(),
        meta,
        episodes: Vec::new(),
        steps: Vec::new(),
        log_lines: Vec::new(),
        truncation: None,
        messages: 0,
        frames: 0,
    };
    let mut cur: Option<Partial> = None;
    loop {
        let m = match pending.pop_front() {
            Some(m) => m,
            None => match scan.next_item()? {
                Some(ScanItem::Message(m)) => m,
                Some(ScanItem::Metadata(_)) => continue,
                None => break,
            },
        };
        log.messages += 1;
        let json = |m: &RawMessage| -> Result<serde_json::Value> {
            serde_json::from_slice(&m.data).map_err(|e| undecodable(&ps, m, "bad JSON", e))
        };
        match &*m.topic {
            topics::EPISODE => {
                let r: EpisodeRecord = serde_json::from_value(json(&m)?)
                    .map_err(|e| undecodable(&ps, &m, "not an acquisition episode record", e))?;
                log.episodes.push(r);
                continue;
            }
            topics::LOG => {
                if let Ok(l) = foxglove::messages::Log::decode(&m.data[..]) {
                    log.log_lines.push(l.message);
                }
                continue;
            }
            _ => {}
        }
        if cur.as_ref().is_some_and(|p| p.index != m.sequence) {
            cur = None; // a frame without its closing sample record: dropped
        }
        let p = cur.get_or_insert_with(|| Partial {
            index: m.sequence,
            ..Default::default()
        });
        match &*m.topic {
            topics::US_IMAGE => p.image = Some(decode_mono8(&ps, &m, &g)?),
            topics::US_LABELS => p.labels = Some(decode_mono8(&ps, &m, &g)?),
            topics::SEG_ANNOTATIONS => p.outlines = decode_outlines(&ps, &m)?,
            topics::ANATOMY_FEATURES => {
                p.features = Some(
                    serde_json::from_value(json(&m)?).map_err(|e| undecodable(&ps, &m, "bad features record", e))?,
                )
            }
            topics::RL_STEP => {
                let s: StepRecord =
                    serde_json::from_value(json(&m)?).map_err(|e| undecodable(&ps, &m, "bad step record", e))?;
                log.steps.push(s.clone());
                p.step = Some(s);
            }
            topics::DATASET_SAMPLE => {
                if let Some(p) = cur.take() {
                    if let (Some(image), Some(step)) = (p.image, p.step) {
                        log.frames += 1;
                        on_frame(RunFrame {
                            index: p.index,
                            geometry: g,
                            image,
                            labels: p.labels,
                            outlines: p.outlines,
                            features: p.features,
                            step,
                        })?;
                    }
                }
            }
            _ => {}
        }
    }
    log.truncation = scan.truncation().map(|t| Truncation {
        frames_recovered: log.frames,
        ..t
    });
    Ok(log)
}

/// What `replay --check` found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CheckReport {
    pub frames: usize,
    /// Frames with a logged action that was re-decided.
    pub actions: usize,
    /// `(episode, step, logged, recomputed)` for every disagreement.
    pub mismatches: Vec<(usize, usize, u8, u8)>,
    /// Largest difference between logged and recomputed Q-values.
    pub max_q_diff: f64,
    /// Largest difference between logged and recomputed states.
    pub max_state_diff: f64,
}

impl CheckReport {
    /// Every re-decided action agrees with the log, and there was at least one to re-decide (a
    /// check of nothing confirms nothing).
    pub fn ok(&self) -> bool {
        self.mismatches.is_empty() && self.actions > 0
    }
}

/// Re-run `perception`, the features and the policy of `agent` on every logged frame and
/// compare states, Q-values and actions with the log. The observation history is rebuilt from
/// the logged actions, so one disagreement does not cascade; refused actions are skipped until
/// the next motion, as in the loop.
pub fn check_run(
    path: &Path,
    agent: &QAgent,
    settings: &LoopSettings,
    perception: &mut dyn Perception,
) -> Result<(RunLog, CheckReport)> {
    let mut policy = DqnPolicy::new(agent);
    let mut report = CheckReport::default();
    let mut extractor: Option<FeatureExtractor> = None;
    let mut prev_action: Option<Action> = None;
    let mut masked = [false; NUM_ACTIONS];
    let log = scan_run(path, |f| {
        if extractor.is_none() {
            extractor = Some(FeatureExtractor::new(&f.geometry, &settings.env.features)?);
        }
        let Some(ex) = extractor.as_mut() else {
            bail!("no feature extractor")
        };
        let percept = perception
            .perceive(&f.to_frame())
            .with_context(|| format!("frame {}", f.index))?;
        let features = percept.features(ex)?;
        let features = settings.perceived_features(features, ex.geometry());
        let terms = anatomy::reward(&features, &settings.priors, &settings.env.reward);
        let state = anatomy::state_with_s_position(&features, terms.s_position);
        match prev_action {
            Some(a) if f.step.step > 0 => policy.observe(a, state),
            _ => policy.begin(state),
        }
        for (a, b) in state.iter().zip(&f.step.state) {
            report.max_state_diff = report.max_state_diff.max(f64::from((a - b).abs()));
        }
        let q = policy.q_values()?;
        for (a, b) in q.iter().zip(&f.step.q_values) {
            report.max_q_diff = report.max_q_diff.max(f64::from((a - b).abs()));
        }
        if f.step.step == 0 {
            masked = [false; NUM_ACTIONS];
        }
        if let Some(logged) = f.step.action {
            report.actions += 1;
            let (mine, _) = settings.stop_check.choose(&q, &masked, &settings.env.reward, &features);
            let mine = mine.0;
            if mine != logged {
                report.mismatches.push((f.step.episode, f.step.step, logged, mine));
            }
            match (&f.step.refused, Action(logged).is_hold()) {
                (Some(_), _) => masked[logged as usize % NUM_ACTIONS] = true,
                (None, false) => masked = [false; NUM_ACTIONS],
                (None, true) => {}
            }
        }
        prev_action = f.step.action.map(Action);
        report.frames += 1;
        Ok(())
    })?;
    Ok((log, report))
}

/// The perception a check needs and the `LoopSettings` of the logged agent.
pub(crate) fn logged_settings(log: &RunLog) -> Result<LoopSettings> {
    let cfg = log
        .agent_config()
        .ok_or_else(|| anyhow!("{}: the metadata has no agent config (not an acquire run?)", log.path))?;
    Ok(LoopSettings {
        env: cfg.env,
        priors: cfg.priors,
        special_case: false,
        stop_check: log.stop_check(),
        assume_lv_px: log.assume_lv_px(),
    })
}

/// Whether two JSON values are equal up to a relative 1e-12 on numbers (serde_json's float
/// parsing may differ from the written value in the last bit).
pub fn json_close(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    use serde_json::Value as V;
    match (a, b) {
        (V::Number(x), V::Number(y)) => match (x.as_f64(), y.as_f64()) {
            (Some(x), Some(y)) => (x - y).abs() <= 1e-12 * x.abs().max(y.abs()).max(1.0),
            _ => x == y,
        },
        (V::Array(x), V::Array(y)) => x.len() == y.len() && x.iter().zip(y).all(|(a, b)| json_close(a, b)),
        (V::Object(x), V::Object(y)) => {
            x.len() == y.len() && x.iter().all(|(k, v)| y.get(k).is_some_and(|w| json_close(v, w)))
        }
        _ => a == b,
    }
}

/// The settings to re-check a run with: the loaded agent's own when they match what the run
/// logged (up to float parsing), else the logged ones (and `false`).
pub fn check_settings(log: &RunLog, agent: &AgentConfig) -> Result<(LoopSettings, bool)> {
    let logged = log
        .config("agent")
        .ok_or_else(|| anyhow!("{}: the metadata has no agent config (not an acquire run?)", log.path))?;
    let mine = serde_json::to_value(agent)?;
    let same = ["env", "priors"].iter().all(|k| match (mine.get(k), logged.get(k)) {
        (Some(a), Some(b)) => json_close(a, b),
        _ => false,
    });
    if same {
        return Ok((
            LoopSettings {
                env: agent.env,
                priors: agent.priors.clone(),
                special_case: false,
                stop_check: log.stop_check(),
                assume_lv_px: log.assume_lv_px(),
            },
            true,
        ));
    }
    Ok((logged_settings(log)?, false))
}
