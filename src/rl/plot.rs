//! Learning curves of a training run as one PNG: training return and success (rolling means over
//! episodes), validation success and steps, TD loss — against transitions collected.

use super::curve::Curve;
use crate::util::plot::{save_panels, Panel, Series, PALETTE};
use anyhow::Result;
use std::path::Path;

/// Rolling mean over the last `w` values, as `(x, mean)` points.
fn rolling(points: &[(f64, f64)], w: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(points.len());
    let mut sum = 0.0;
    for (i, &(x, y)) in points.iter().enumerate() {
        sum += y;
        if i >= w {
            sum -= points[i - w].1;
        }
        out.push((x, sum / (i + 1).min(w) as f64));
    }
    out
}

/// Write the learning curves of `curve` to `path`.
pub(super) fn learning_curves(curve: &Curve, path: &Path) -> Result<()> {
    let kx = |s: usize| s as f64 / 1000.0;
    let ep = &curve.episodes;
    let ret: Vec<(f64, f64)> = ep.iter().map(|e| (kx(e.step), e.episode_return)).collect();
    let succ: Vec<(f64, f64)> = ep
        .iter()
        .map(|e| (kx(e.step), if e.success { 1.0 } else { 0.0 }))
        .collect();
    let loss: Vec<(f64, f64)> = ep.iter().filter_map(|e| e.loss.map(|l| (kx(e.step), l))).collect();
    let vs: Vec<(f64, f64)> = curve.evals.iter().map(|v| (kx(v.step), v.success_rate)).collect();
    let vsteps: Vec<(f64, f64)> = curve.evals.iter().map(|v| (kx(v.step), v.mean_steps)).collect();
    let w = 100;
    let s = |name: &str, points: Vec<(f64, f64)>, c: usize| Series {
        name: name.into(),
        points,
        color: PALETTE[c],
    };
    let x_label = "transitions (thousands)".to_string();
    let panels = vec![
        Panel {
            title: "training episode return".into(),
            x_label: x_label.clone(),
            y_label: "return".into(),
            series: vec![s(&format!("mean of last {w}"), rolling(&ret, w), 0)],
            x_marker: None,
        },
        Panel {
            title: "success rate".into(),
            x_label: x_label.clone(),
            y_label: "success".into(),
            series: vec![
                s(
                    &format!("training (epsilon-greedy, at T), last {w}"),
                    rolling(&succ, w),
                    0,
                ),
                s("validation (greedy, stop rule)", vs, 1),
            ],
            x_marker: None,
        },
        Panel {
            title: "validation mean steps (stop rule)".into(),
            x_label: x_label.clone(),
            y_label: "steps".into(),
            series: vec![s("validation", vsteps, 1)],
            x_marker: None,
        },
        Panel {
            title: "TD loss (Huber)".into(),
            x_label,
            y_label: "loss".into(),
            series: vec![s(&format!("mean of last {w} episodes"), rolling(&loss, w), 3)],
            x_marker: None,
        },
    ];
    save_panels(path, &panels, 2, 560, 360)
}
