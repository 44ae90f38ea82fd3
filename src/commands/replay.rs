//! `usview replay run.mcap`: the results table of a logged acquisition, the representative-
//! acquisition figure (`--report`), and the re-check of perception and policy (`--check`).
use crate::acquire::replay::{check_run, check_settings, scan_run, RunLog};
use crate::acquire::report::{pick_episodes, save_report, spread_steps, ReportEpisode, Snapshot};
use crate::acquire::{LabelsPerception, Perception, PerceptionKind, SegPerception};
use crate::rl;
use crate::util;
use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Summarise a run MCAP written by `usview acquire`: the results table of its finished
/// episodes. A file cut short (crash) is read up to the cut, with a warning naming how much was
/// recovered.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The run MCAP.
    pub run: PathBuf,
    /// Draw the representative-acquisition figure (Q-values with the chosen action, segmented
    /// frames, B-mode snapshots at chosen steps) into this PNG.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Episodes of the figure (repeat the flag); default: a representative moderate and severe one.
    #[arg(long = "episode")]
    pub episodes: Vec<usize>,
    /// Steps of the figure, e.g. `0,10,20` (default: `--snapshots` steps spread over the episode).
    #[arg(long)]
    pub steps: Option<String>,
    /// Number of snapshots per episode when `--steps` is not given.
    #[arg(long, default_value_t = 5)]
    pub snapshots: usize,
    /// Re-run perception and the policy on the logged frames and confirm the logged actions
    /// (labels perception: the logged label slices; seg: the model on the logged images).
    #[arg(long)]
    pub check: bool,
    /// Agent weights for --check (default: the ones the run logged).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Segmenter weights for --check of a seg run (default: the ones the run logged).
    #[arg(long)]
    pub seg_weights: Option<PathBuf>,
    /// Segmenter arithmetic for --check (default: what the run logged; exact for older runs).
    #[arg(long, value_enum)]
    pub precision: Option<crate::seg::Precision>,
    #[command(flatten)]
    pub threads: super::args::Threads,
    #[command(flatten)]
    pub device: super::args::DeviceArg,
    /// Write the summary (and the check) as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Plot the chamber areas over the frames of the `--episode`s (default: the first two):
    /// perceived and ground truth of LV, RV, LA and RA, and the cardiac phase of a beating heart.
    #[arg(long)]
    pub areas: Option<PathBuf>,
}

/// One frame of `--areas`: step, perceived and ground-truth areas of LV, RV, LA, RA, and phase.
type AreaRow = (f64, [f64; 4], Option<[f64; 4]>, Option<f64>);

/// `--areas`: the chambers' areas through the episodes, one panel per episode.
fn run_areas(a: &Args, out: &Path) -> Result<()> {
    use crate::util::plot::{save_panels, Panel, Series, PALETTE};
    const CHAMBERS: [&str; 4] = ["LV", "RV", "LA", "RA"];
    let wanted: Vec<usize> = if a.episodes.is_empty() {
        vec![0, 1]
    } else {
        a.episodes.clone()
    };
    let code = |c: &str| {
        crate::anatomy::Entity::ALL
            .iter()
            .find(|x| x.name() == c)
            .map(|x| x.code())
            .unwrap_or(0)
    };
    let mut rows: std::collections::BTreeMap<usize, Vec<AreaRow>> = Default::default();
    let log = crate::acquire::replay::scan_run(&a.run, |f| {
        let e = f.step.episode;
        if !wanted.contains(&e) {
            return Ok(());
        }
        let Some(feat) = &f.features else { return Ok(()) };
        let perceived = CHAMBERS.map(|c| feat.areas.get(c).copied().unwrap_or(0) as f64);
        let gt = f
            .labels
            .as_ref()
            .map(|l| CHAMBERS.map(|c| l.iter().filter(|&&v| v == code(c)).count() as f64));
        rows.entry(e)
            .or_default()
            .push((f.step.step as f64, perceived, gt, feat.cardiac_phase));
        Ok(())
    })?;
    if rows.is_empty() {
        bail!("{}: none of the episodes {wanted:?} has frames with features", log.path);
    }
    let mut panels = Vec::new();
    for (e, r) in &rows {
        let mut series = Vec::new();
        for (k, c) in CHAMBERS.iter().enumerate() {
            series.push(Series {
                name: format!("{c} perceived"),
                points: r.iter().map(|row| (row.0, row.1[k])).collect(),
                color: PALETTE[k],
            });
            if r.iter().all(|row| row.2.is_some()) {
                series.push(Series {
                    name: format!("{c} truth"),
                    points: r
                        .iter()
                        .map(|row| (row.0, row.2.map(|g| g[k]).unwrap_or(0.0)))
                        .collect(),
                    color: PALETTE[4 + k],
                });
            }
        }
        panels.push(Panel {
            title: format!("episode {e}: chamber areas"),
            x_label: "step".into(),
            y_label: "pixels".into(),
            series,
            x_marker: None,
        });
        if r.iter().all(|row| row.3.is_some()) {
            panels.push(Panel {
                title: format!("episode {e}: cardiac phase (0 = end-diastole, 0.35 = end-systole)"),
                x_label: "step".into(),
                y_label: "phase".into(),
                series: vec![Series {
                    name: "phase".into(),
                    points: r.iter().map(|row| (row.0, row.3.unwrap_or(0.0))).collect(),
                    color: PALETTE[7],
                }],
                x_marker: None,
            });
        }
    }
    let cols = if panels.len() > rows.len() { 2 } else { 1 };
    save_panels(out, &panels, cols, 720, 360)?;
    println!(
        "replay: chamber areas of episodes {:?} -> {}",
        rows.keys().collect::<Vec<_>>(),
        out.display()
    );
    Ok(())
}

fn warn_truncation(log: &RunLog) {
    if let Some(t) = &log.truncation {
        let lost = if t.chunks_skipped > 0 {
            format!(
                "; skipped {} damaged chunks ({} messages lost)",
                t.chunks_skipped, t.messages_lost
            )
        } else {
            String::new()
        };
        eprintln!(
            "replay: warning: {} is cut short or damaged ({}); recovered {} messages ({} frames, {} finished episodes){lost}",
            log.path,
            t.cause,
            t.messages_recovered,
            t.frames_recovered,
            log.episodes.len()
        );
    }
}

fn describe(log: &RunLog) -> String {
    format!(
        "{} episodes, {} frames, perception {}, agent {}, tool {}",
        log.episodes.len(),
        log.frames,
        log.perception().map(|p| p.name()).unwrap_or("?"),
        log.weights()
            .map(|w| w.display().to_string())
            .unwrap_or_else(|| "?".into()),
        log.meta.tool_version
    )
}

fn run_check(a: &Args, probe: &RunLog) -> Result<(RunLog, CheckJson)> {
    let weights = a
        .weights
        .clone()
        .or_else(|| probe.weights())
        .context("the run did not log its agent weights: pass --weights")?;
    let (agent, agent_cfg) = rl::load_agent(&weights)?;
    let (settings, same) = check_settings(probe, &agent_cfg)?;
    if !same {
        eprintln!(
            "replay: warning: {} has other MDP settings or priors than the run logged; checking with the logged ones",
            weights.display()
        );
    }
    let mut perception: Box<dyn Perception> = match probe.perception() {
        Some(PerceptionKind::Labels) => Box::new(LabelsPerception),
        Some(PerceptionKind::Seg) => {
            let w = a
                .seg_weights
                .clone()
                .or_else(|| probe.seg_weights())
                .context("the run did not log its segmenter weights: pass --seg-weights")?;
            let device = a.device.resolve()?;
            let precision = a
                .precision
                .or_else(|| probe.seg_precision())
                .unwrap_or(crate::seg::Precision::Exact);
            // at `auto`, the path the run took, where it runs here (a replay on the machine of
            // the run re-decides on the same numbers even after `auto` timed again)
            let logged = (precision == crate::seg::Precision::Auto)
                .then(|| probe.seg_auto_path())
                .flatten()
                .and_then(|name| crate::seg::auto::FastPath::named(&name, device));
            let seg = match logged {
                Some(path) => SegPerception::load_in_path(&w, device, path)?,
                None => SegPerception::load(&w, device, precision)?,
            };
            Box::new(seg.with_conf(probe.seg_conf()))
        }
        None => bail!("{}: the run did not log its perception", probe.path),
    };
    let (log, report) = check_run(&a.run, &agent, &settings, perception.as_mut())?;
    println!(
        "replay: check with {} ({}): {} frames, {} actions re-decided, {} differ; max |dq| {:.2e}, max |dstate| {:.2e}",
        perception.describe(),
        weights.display(),
        report.frames,
        report.actions,
        report.mismatches.len(),
        report.max_q_diff,
        report.max_state_diff
    );
    for (e, s, logged, mine) in report.mismatches.iter().take(10) {
        println!("  episode {e} step {s}: logged a{logged}, recomputed a{mine}");
    }
    let j = CheckJson {
        actions: report.actions,
        frames: report.frames,
        max_q_diff: report.max_q_diff,
        max_state_diff: report.max_state_diff,
        mismatches: report.mismatches.len(),
        ok: report.ok(),
    };
    if report.actions == 0 {
        bail!("check failed: the run has no logged action to re-decide");
    }
    if !report.ok() {
        bail!(
            "check failed: {} of {} actions differ from the log",
            report.mismatches.len(),
            report.actions
        );
    }
    Ok((log, j))
}

fn run_report(a: &Args, log: &RunLog, out: &Path) -> Result<()> {
    let episodes = if a.episodes.is_empty() {
        let mut e = pick_episodes(&log.episodes, 2);
        if e.is_empty() {
            e.extend(log.incomplete_episodes().first().map(|x| x.0));
        }
        e
    } else {
        a.episodes.clone()
    };
    if episodes.is_empty() {
        bail!("{}: no episode to draw", log.path);
    }
    let fixed: Option<Vec<usize>> = match &a.steps {
        Some(s) => Some(util::parse_seeds(s)?.into_iter().map(|v| v as usize).collect()),
        None => None,
    };
    let mut wanted: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for &e in &episodes {
        let steps = log.episode_steps(e);
        let Some(last) = steps.last().map(|s| s.step) else {
            bail!(
                "{}: episode {e} has no frames (the run has episodes 0..{})",
                log.path,
                log.steps.last().map(|s| s.episode + 1).unwrap_or(0)
            );
        };
        let chosen = match &fixed {
            Some(v) => v.iter().copied().filter(|&s| s <= last).collect(),
            None => spread_steps(last, a.snapshots.max(1)),
        };
        wanted.insert(e, chosen);
    }
    let mut snaps: BTreeMap<usize, Vec<Snapshot>> = BTreeMap::new();
    scan_run(&a.run, |f| {
        if wanted.get(&f.step.episode).is_some_and(|s| s.contains(&f.step.step)) {
            snaps.entry(f.step.episode).or_default().push(Snapshot {
                step: f.step.clone(),
                frame: f,
            });
        }
        Ok(())
    })?;
    let blocks: Vec<ReportEpisode> = episodes
        .iter()
        .map(|&e| ReportEpisode {
            record: log.episodes.iter().find(|r| r.episode == e).cloned(),
            episode: e,
            snapshots: snaps.remove(&e).unwrap_or_default(),
        })
        .collect();
    let name = a
        .run
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    save_report(out, &name, &blocks)?;
    println!(
        "replay: figure of episodes {:?} (steps {:?}) -> {}",
        episodes,
        wanted.values().collect::<Vec<_>>(),
        out.display()
    );
    Ok(())
}

pub fn run(a: Args) -> Result<()> {
    {
        let mut inputs = vec![a.run.clone()];
        for w in a.weights.iter().chain(&a.seg_weights) {
            inputs.extend(crate::util::with_sidecars(w));
        }
        crate::util::check_outputs(
            &[
                ("--report", a.report.as_deref()),
                ("--json", a.json.as_deref()),
                ("--areas", a.areas.as_deref()),
            ],
            &inputs,
        )?;
    }
    a.threads.apply()?;
    let probe = scan_run(&a.run, |_| Ok(()))?;
    warn_truncation(&probe);
    println!("replay: {}: {}", a.run.display(), describe(&probe));
    for (e, frames) in probe.incomplete_episodes() {
        println!("replay: episode {e} did not finish ({frames} frames logged); not in the table");
    }
    if probe.frames == 0 {
        bail!(
            "{}: no whole frame could be read (nothing to summarise or check)",
            a.run.display()
        );
    }
    let summary = probe.summary();
    println!("{}", summary.table());
    let check = if a.check { Some(run_check(&a, &probe)?.1) } else { None };
    if let Some(p) = &a.report {
        run_report(&a, &probe, p)?;
    }
    if let Some(p) = &a.areas {
        run_areas(&a, p)?;
    }
    if let Some(j) = &a.json {
        let out = ReplayJson {
            check,
            summary: &summary,
            truncation: probe.truncation.as_ref().map(|t| TruncationJson {
                cause: &t.cause,
                chunks_skipped: t.chunks_skipped,
                frames_recovered: t.frames_recovered,
                messages_lost: t.messages_lost,
                messages_recovered: t.messages_recovered,
            }),
        };
        util::write_json(j, &out)?;
    }
    Ok(())
}

/// The `--json` file of `replay`: the run's summary, the `--check` result and the damage found.
#[derive(serde::Serialize)]
struct ReplayJson<'a> {
    /// The `--check` result; absent without `--check`.
    #[serde(skip_serializing_if = "Option::is_none")]
    check: Option<CheckJson>,
    /// The run's acquisition summary (its keys at the top level).
    #[serde(flatten)]
    summary: &'a crate::acquire::AcquireSummary,
    /// How much of a cut-short or damaged log came back; `null` for a whole log.
    truncation: Option<TruncationJson<'a>>,
}

/// `replay --check`: the logged actions re-decided from the logged frames.
#[derive(serde::Serialize)]
struct CheckJson {
    /// Actions re-decided.
    actions: usize,
    /// Frames read.
    frames: usize,
    /// Largest |Q difference| between the log and the recomputation.
    max_q_diff: f64,
    /// Largest |state difference|.
    max_state_diff: f64,
    /// Actions that differ from the log.
    mismatches: usize,
    /// Whether every action matched (within tolerance).
    ok: bool,
}

/// How much of a damaged run log was recovered.
#[derive(serde::Serialize)]
struct TruncationJson<'a> {
    /// Why the log is incomplete.
    cause: &'a str,
    /// Damaged chunks skipped.
    chunks_skipped: u64,
    /// Whole frames recovered.
    frames_recovered: u64,
    /// Messages of the skipped chunks (a lower bound when an index is damaged too).
    messages_lost: u64,
    /// Messages recovered from whole chunks.
    messages_recovered: u64,
}
