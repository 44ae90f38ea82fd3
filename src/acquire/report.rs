//! The representative-acquisition figure (paper Fig. `globalScan`): for each chosen episode, one
//! column per chosen step with three rows — the Q-value of every action with the chosen one in
//! red, the segmented frame (perceived classes over the B-mode image), and the B-mode snapshot.

use super::records::{EpisodeRecord, StepRecord, StopReason};
use super::replay::RunFrame;
use crate::anatomy::DeviationLevel;
use crate::logs::polygon;
use crate::sim::Action;
use anyhow::{anyhow, Result};
use image::{Rgb, RgbImage};
use plotters::prelude::*;
use std::path::Path;

/// Pixel size of one image cell.
const CELL: u32 = 200;
/// Height of the Q-value chart.
const BARS_H: u32 = 150;
/// Height of an episode's title strip.
const TITLE_H: u32 = 30;
/// Gap between columns and blocks.
const GAP: u32 = 8;
/// Width of the row-label strip.
const LABEL_W: u32 = 26;

fn init_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
    });
}

/// One panel column: the step record and its frame.
pub struct Snapshot {
    pub step: StepRecord,
    pub frame: RunFrame,
}

/// One episode of the figure.
pub struct ReportEpisode {
    pub record: Option<EpisodeRecord>,
    pub episode: usize,
    pub snapshots: Vec<Snapshot>,
}

/// Default episodes of the figure: a representative moderate and a representative severe
/// episode (the paper's (a) and (b)), then mild, then the first episodes; at most `n`. The
/// representative of a level is the median-length episode among its successes ended by the stop
/// rule (else among its successes, else among all of it).
pub fn pick_episodes(eps: &[EpisodeRecord], n: usize) -> Vec<usize> {
    let mut out = Vec::new();
    for level in [DeviationLevel::Moderate, DeviationLevel::Severe, DeviationLevel::Mild] {
        if out.len() >= n {
            break;
        }
        let of_level: Vec<&EpisodeRecord> = eps.iter().filter(|e| e.deviation_level == level).collect();
        let stopped: Vec<&EpisodeRecord> = of_level
            .iter()
            .copied()
            .filter(|e| e.success && e.stop == StopReason::Holds)
            .collect();
        let succeeded: Vec<&EpisodeRecord> = of_level.iter().copied().filter(|e| e.success).collect();
        let mut pool = [stopped, succeeded, of_level]
            .into_iter()
            .find(|p| !p.is_empty())
            .unwrap_or_default();
        pool.sort_by_key(|e| (e.steps, e.episode));
        if let Some(e) = pool.get(pool.len() / 2) {
            out.push(e.episode);
        }
    }
    for e in eps {
        if out.len() >= n {
            break;
        }
        if !out.contains(&e.episode) {
            out.push(e.episode);
        }
    }
    out.truncate(n);
    out.sort_unstable();
    out
}

/// `count` steps spread evenly over `0..=last` (first and last included, no duplicates).
pub fn spread_steps(last: usize, count: usize) -> Vec<usize> {
    if count <= 1 || last == 0 {
        return vec![last];
    }
    let mut v: Vec<usize> = (0..count)
        .map(|i| ((i as f64) * last as f64 / (count - 1) as f64).round() as usize)
        .collect();
    v.dedup();
    v
}

fn to_rgb(gray: &[u8], w: usize, h: usize) -> RgbImage {
    RgbImage::from_fn(w as u32, h as u32, |x, y| {
        let v = gray[y as usize * w + x as usize];
        Rgb([v, v, v])
    })
}

/// The B-mode frame with the perceived classes blended in and their boundaries drawn.
fn segmented(frame: &RunFrame) -> RgbImage {
    let (w, h) = (frame.geometry.width, frame.geometry.height);
    let map = polygon::rasterize(&frame.outlines, w, h);
    crate::util::imaging::overlay_class_map(&frame.image, &map, w, h)
}

fn draw_err<E: std::error::Error + Send + Sync + 'static>(e: E) -> anyhow::Error {
    anyhow::Error::new(e).context("drawing the report")
}

/// Render a plotters drawing of `w x h` into an image.
fn plot(
    w: u32,
    h: u32,
    draw: impl FnOnce(&DrawingArea<BitMapBackend, plotters::coord::Shift>) -> Result<()>,
) -> Result<RgbImage> {
    init_font();
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        draw(&root)?;
        root.present().map_err(draw_err)?;
    }
    RgbImage::from_raw(w, h, buf).ok_or_else(|| anyhow!("report buffer size"))
}

/// A white strip of `w x h` with `text` at font size `size`.
pub(crate) fn text_strip(text: &str, w: u32, h: u32, size: u32) -> Result<RgbImage> {
    plot(w, h, |a| {
        a.draw(&Text::new(
            text.to_string(),
            (4, (h as i32 - size as i32) / 2),
            ("sans-serif", size).into_font(),
        ))
        .map_err(draw_err)
    })
}

fn vertical_label(text: &str, h: u32) -> Result<RgbImage> {
    plot(LABEL_W, h, |a| {
        let style = ("sans-serif", 13).into_font().transform(FontTransform::Rotate270);
        a.draw(&Text::new(
            text.to_string(),
            (6, h as i32 / 2 + 4 * text.len() as i32),
            style,
        ))
        .map_err(draw_err)
    })
}

/// Q-value bars of one frame; the chosen action in red.
fn q_bars(step: &StepRecord) -> Result<RgbImage> {
    let q: Vec<f64> = step.q_values.iter().map(|&v| f64::from(v)).collect();
    // Bars rise from just below the smallest Q-value, so that close values stay distinguishable.
    let (lo, hi) = q
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| (l.min(v), h.max(v)));
    let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
    let pad = ((hi - lo) * 0.15).max(1e-3);
    let base = lo - pad;
    let title = match step.action {
        Some(a) => format!("step {}: {}", step.step, Action(a).label()),
        None => format!("step {}: stop", step.step),
    };
    plot(CELL, BARS_H, |area| {
        let mut chart = ChartBuilder::on(area)
            .caption(title, ("sans-serif", 14))
            .margin(4)
            .x_label_area_size(18)
            .y_label_area_size(36)
            .build_cartesian_2d(-0.6f64..6.6f64, base..(hi + pad))
            .map_err(draw_err)?;
        let fmt = |x: &f64| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && (0.0..7.0).contains(&i) {
                format!("a{}", i as usize)
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(7)
            .x_label_formatter(&fmt)
            .y_labels(4)
            .label_style(("sans-serif", 10))
            .draw()
            .map_err(draw_err)?;
        let chosen = step.action.map(usize::from);
        chart
            .draw_series(q.iter().enumerate().map(|(i, &v)| {
                let color = if Some(i) == chosen {
                    RGBColor(214, 39, 40)
                } else {
                    RGBColor(150, 150, 150)
                };
                Rectangle::new([(i as f64 - 0.38, base), (i as f64 + 0.38, v)], color.filled())
            }))
            .map_err(draw_err)?;
        Ok(())
    })
}

fn resize(img: &RgbImage) -> RgbImage {
    image::imageops::resize(img, CELL, CELL, image::imageops::FilterType::Triangle)
}

/// Draw the figure and save it as PNG.
pub fn save_report(path: &Path, run_name: &str, episodes: &[ReportEpisode]) -> Result<()> {
    let cols = episodes.iter().map(|e| e.snapshots.len()).max().unwrap_or(0).max(1) as u32;
    let width = LABEL_W + cols * (CELL + GAP) + GAP;
    let block_h = TITLE_H + BARS_H + 2 * CELL + 3 * GAP;
    let header_h = 28;
    let height = header_h + episodes.len().max(1) as u32 * (block_h + GAP);
    let mut fig = RgbImage::from_pixel(width, height, Rgb([255, 255, 255]));
    let header = text_strip(
        &format!("{run_name}: Q-values (red = chosen action) | segmented frame | B-mode snapshot"),
        width,
        header_h,
        15,
    )?;
    image::imageops::replace(&mut fig, &header, 0, 0);
    for (b, ep) in episodes.iter().enumerate() {
        let y0 = header_h + b as u32 * (block_h + GAP);
        let letter = (b'a' + (b % 26) as u8) as char;
        let title = match &ep.record {
            Some(r) => format!(
                "({letter}) episode {} on {}: {} deviation, {} after {} steps ({}, {:.2} s){}",
                r.episode,
                r.volume,
                r.deviation_level,
                if r.success { "success" } else { "failure" },
                r.steps,
                match r.stop {
                    StopReason::Holds => "stop rule",
                    StopReason::Horizon => "horizon",
                },
                r.time_s,
                r.plane_error_deg
                    .map(|e| format!(", plane error {e:.1} deg"))
                    .unwrap_or_default()
            ),
            None => format!("({letter}) episode {} (incomplete)", ep.episode),
        };
        image::imageops::replace(&mut fig, &text_strip(&title, width, TITLE_H, 14)?, 0, i64::from(y0));
        let rows_y = [
            y0 + TITLE_H,
            y0 + TITLE_H + BARS_H + GAP,
            y0 + TITLE_H + BARS_H + CELL + 2 * GAP,
        ];
        for (label, (y, h)) in ["Q-values", "segmentation", "snapshot"].iter().zip([
            (rows_y[0], BARS_H),
            (rows_y[1], CELL),
            (rows_y[2], CELL),
        ]) {
            image::imageops::replace(&mut fig, &vertical_label(label, h)?, 0, i64::from(y));
        }
        for (c, s) in ep.snapshots.iter().enumerate() {
            let x = i64::from(LABEL_W + GAP + c as u32 * (CELL + GAP));
            image::imageops::replace(&mut fig, &q_bars(&s.step)?, x, i64::from(rows_y[0]));
            image::imageops::replace(&mut fig, &resize(&segmented(&s.frame)), x, i64::from(rows_y[1]));
            let raw = to_rgb(&s.frame.image, s.frame.geometry.width, s.frame.geometry.height);
            image::imageops::replace(&mut fig, &resize(&raw), x, i64::from(rows_y[2]));
        }
    }
    crate::util::imaging::save_png(&fig, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(episode: usize, level: &str, success: bool, steps: usize, stop: &str) -> EpisodeRecord {
        serde_json::from_value(serde_json::json!({
            "episode": episode, "volume": "v", "deviation_level": level, "success": success,
            "perceived_success": success, "ground_truth": true, "steps": steps, "frames": steps + 1,
            "stop": stop, "time_s": 1.0, "loop_hz": 10.0, "refused": 0, "episode_return": 0.0,
            "first_frame": 0, "initial_pose_mm_xyzw": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
            "final_pose_mm_xyzw": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], "render_seed": 0
        }))
        .unwrap()
    }

    #[test]
    fn representative_episodes_are_median_successes_per_level() {
        let eps = [
            ep(0, "moderate", true, 100, "horizon"),
            ep(1, "moderate", true, 20, "holds"),
            ep(2, "moderate", true, 40, "holds"),
            ep(3, "moderate", true, 30, "holds"),
            ep(4, "severe", false, 100, "horizon"),
            ep(5, "mild", true, 10, "holds"),
        ];
        assert_eq!(pick_episodes(&eps, 2), vec![3, 4]);
        assert_eq!(pick_episodes(&eps, 3), vec![3, 4, 5]);
        assert_eq!(pick_episodes(&eps[..1], 2), vec![0]);
    }
    #[test]
    fn steps_spread_and_include_the_ends() {
        assert_eq!(spread_steps(20, 5), vec![0, 5, 10, 15, 20]);
        assert_eq!(spread_steps(2, 5), vec![0, 1, 2]);
        assert_eq!(spread_steps(0, 5), vec![0]);
        assert_eq!(spread_steps(7, 1), vec![7]);
    }
}
