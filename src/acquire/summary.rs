//! The results of a run (paper Sec. III-B, phantom trials): success and mean acquisition time per
//! deviation level and overall, plane error and loop rate — the `--json` fields and the table
//! that `acquire` and `replay` print.

use super::records::{EpisodeRecord, StageTimes};
use crate::anatomy::DeviationLevel;
use crate::rl::Stats;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;

/// Results of one deviation level (`null` when the level has no episode).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LevelResult {
    pub count: usize,
    pub successes: usize,
    pub success_rate: Option<f64>,
    pub mean_steps: Option<f64>,
    pub mean_time_s: Option<f64>,
}

/// Results of a run over its finished episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AcquireSummary {
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// Success as the perception saw it (equals `success_rate` with labels perception).
    pub perceived_success_rate: f64,
    pub mean_steps: f64,
    /// Mean wall time from placing the probe to the stop.
    pub mean_time_s: f64,
    /// Frames per second over all episodes (perception → action → robot cycles).
    pub loop_hz: f64,
    /// `mild`, `moderate`, `severe`.
    pub by_level: BTreeMap<String, LevelResult>,
    /// Angle between the final and reference image planes (simulation).
    pub plane_error_deg: Stats,
    pub in_plane_error_deg: Stats,
    /// Fraction of episodes ended by the stop rule (the rest reached the horizon).
    pub stop_rate: f64,
    /// Commands the robot refused, all episodes.
    pub refused_commands: usize,
    /// Mean time per frame of each stage (ms), when known.
    #[serde(default)]
    pub frame_ms: Option<StageTimes>,
}

fn mean(xs: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = xs.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

impl AcquireSummary {
    /// Summary of finished episodes; `frame_ms` = mean stage times per frame when measured.
    pub fn of(eps: &[EpisodeRecord], frame_ms: Option<StageTimes>) -> Self {
        let n = eps.len();
        let rate = |k: usize| if n == 0 { 0.0 } else { k as f64 / n as f64 };
        let successes = eps.iter().filter(|e| e.success).count();
        let mut by_level = BTreeMap::new();
        for level in [DeviationLevel::Mild, DeviationLevel::Moderate, DeviationLevel::Severe] {
            let o: Vec<&EpisodeRecord> = eps.iter().filter(|e| e.deviation_level == level).collect();
            let s = o.iter().filter(|e| e.success).count();
            by_level.insert(
                level.name().to_string(),
                LevelResult {
                    count: o.len(),
                    successes: s,
                    success_rate: (!o.is_empty()).then(|| s as f64 / o.len() as f64),
                    mean_steps: mean(o.iter().map(|e| e.steps as f64)),
                    mean_time_s: mean(o.iter().map(|e| e.time_s)),
                },
            );
        }
        let frames: usize = eps.iter().map(|e| e.frames).sum();
        let secs: f64 = eps.iter().map(|e| e.time_s).sum();
        let pe: Vec<f64> = eps.iter().filter_map(|e| e.plane_error_deg).collect();
        let ie: Vec<f64> = eps.iter().filter_map(|e| e.in_plane_error_deg).collect();
        Self {
            episodes: n,
            successes,
            success_rate: rate(successes),
            perceived_success_rate: rate(eps.iter().filter(|e| e.perceived_success).count()),
            mean_steps: mean(eps.iter().map(|e| e.steps as f64)).unwrap_or(0.0),
            mean_time_s: mean(eps.iter().map(|e| e.time_s)).unwrap_or(0.0),
            loop_hz: if secs > 0.0 { frames as f64 / secs } else { 0.0 },
            by_level,
            plane_error_deg: Stats::of(&pe),
            in_plane_error_deg: Stats::of(&ie),
            stop_rate: rate(
                eps.iter()
                    .filter(|e| e.stop == super::records::StopReason::Holds)
                    .count(),
            ),
            refused_commands: eps.iter().map(|e| e.refused).sum(),
            frame_ms,
        }
    }

    /// The paper's results table, plus plane error and loop rate.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "  deviation   episodes   success          mean steps   mean time (s)"
        );
        let row = |s: &mut String, name: &str, count: usize, succ: usize, steps: Option<f64>, time: Option<f64>| {
            let pct = if count > 0 {
                format!("{:5.1}%", 100.0 * succ as f64 / count as f64)
            } else {
                "    -".into()
            };
            let f = |v: Option<f64>, p: usize| v.map(|v| format!("{v:.p$}")).unwrap_or_else(|| "-".into());
            let _ = writeln!(
                s,
                "  {name:<10} {count:>8}   {pct} ({succ}/{count}){:>pad$}{:>10}   {:>13}",
                "",
                f(steps, 1),
                f(time, 2),
                pad = 8usize.saturating_sub(format!("{succ}/{count}").len())
            );
        };
        for level in ["mild", "moderate", "severe"] {
            if let Some(l) = self.by_level.get(level) {
                row(&mut s, level, l.count, l.successes, l.mean_steps, l.mean_time_s);
            }
        }
        row(
            &mut s,
            "overall",
            self.episodes,
            self.successes,
            (self.episodes > 0).then_some(self.mean_steps),
            (self.episodes > 0).then_some(self.mean_time_s),
        );
        let pe = &self.plane_error_deg;
        let ie = &self.in_plane_error_deg;
        let _ = writeln!(
            s,
            "  plane error at the stop: mean {:.1} deg, median {:.1}, p90 {:.1}; in-plane mean {:.1} deg",
            pe.mean, pe.median, pe.p90, ie.mean
        );
        let _ = write!(
            s,
            "  loop rate: {:.1} Hz; stopped by the rule {:.0}%, perceived success {:.1}%, refused commands {}",
            self.loop_hz,
            100.0 * self.stop_rate,
            100.0 * self.perceived_success_rate,
            self.refused_commands
        );
        if let Some(t) = &self.frame_ms {
            let _ = write!(
                s,
                "\n  per frame: robot {:.2} ms, image {:.2} ms, perception {:.2} ms, policy {:.2} ms",
                t.robot_ms, t.image_ms, t.perception_ms, t.policy_ms
            );
            if t.log_ms > 0.0 {
                let _ = write!(s, ", log hand-off {:.2} ms", t.log_ms);
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquire::records::StopReason;

    fn ep(level: DeviationLevel, success: bool, steps: usize, time_s: f64) -> EpisodeRecord {
        EpisodeRecord {
            episode: 0,
            volume: "v".into(),
            phantom_seed: None,
            deviation_level: level,
            success,
            perceived_success: success,
            ground_truth: true,
            steps,
            frames: steps + 1,
            stop: StopReason::Holds,
            time_s,
            loop_hz: (steps + 1) as f64 / time_s,
            plane_error_deg: Some(2.0),
            in_plane_error_deg: Some(1.0),
            initial_plane_error_deg: Some(20.0),
            refused: 0,
            episode_return: 0.0,
            first_frame: 0,
            initial_pose_mm_xyzw: [0.0; 7],
            final_pose_mm_xyzw: [0.0; 7],
            render_seed: 0,
            sim_time_s: None,
        }
    }

    #[test]
    fn levels_and_rates() {
        let eps = [
            ep(DeviationLevel::Mild, true, 9, 1.0),
            ep(DeviationLevel::Severe, true, 19, 2.0),
            ep(DeviationLevel::Severe, false, 99, 3.0),
        ];
        let s = AcquireSummary::of(&eps, None);
        assert_eq!(s.episodes, 3);
        assert!((s.success_rate - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(s.by_level["severe"].count, 2);
        assert_eq!(s.by_level["severe"].mean_time_s, Some(2.5));
        assert_eq!(s.by_level["moderate"].success_rate, None);
        assert!((s.loop_hz - 130.0 / 6.0).abs() < 1e-9);
        let t = s.table();
        assert!(
            t.contains("overall") && t.contains("66.7%") && t.contains("(1/2)"),
            "{t}"
        );
        assert_eq!(AcquireSummary::of(&[], None).loop_hz, 0.0);
    }
}
