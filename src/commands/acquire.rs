//! `usview acquire --robot-sim`: the closed loop on test phantoms (or a volume) with the shipped
//! agent and segmenter, the paper's results table, the run MCAP and `--json`.
use super::args::{ThreadChoice, AUTO_MAX_THREADS};
use crate::acquire::{
    find_default_seg_weights, scene, AcquireSummary, ClosedLoop, EpisodeRecord, EpisodeSpec, GateWindow,
    LabelsPerception, LiveServer, LoopSettings, Perception, PerceptionKind, RenderSource, RunLogger, SegPerception,
    SimRobot, SimRobotConfig, ThreadCalibration, ThreadRecheck, DEFAULT_LIVE_ADDR, DEFAULT_SEG_WEIGHTS,
};
use crate::anatomy::DeviationLevel;
use crate::logs::{LogWriter, UsviewMetadata};
use crate::mdp::InitMode;
use crate::mdp::{phantom_volumes, EnvVolume};
use crate::rl::{self, EvalSet};
use crate::sim::SectorGeometry;
use crate::util;
use crate::volume::cycle::HeartRate;
use crate::volume::phantom::PhantomConfig;
use crate::volume::reference::ReferenceConfig;
use anyhow::{bail, Context, Result};
use foxglove::messages::log::Level;
use rand::RngExt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The shipped agent.
pub const DEFAULT_WEIGHTS: &str = "weights/dqn-a4c.safetensors";
/// ECG gating of a beating-heart run (`--gate`).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Gate {
    /// Frames at the scanner's frame rate, whatever the phase.
    None,
    /// Frames at end-diastole only (one per beat).
    Ed,
    /// Frames whose cardiac phase lies in `--gate-phases`: by default the end-diastolic plateau
    /// around the R wave (pre-systole and isovolumic contraction: the ventricles at their ED
    /// volume, the atria within 5 % of their smallest), about two frames per beat at 30 Hz.
    Window,
}

/// `FROM..TO`, two cardiac phases in [0, 1) that differ.
fn parse_phase_window(s: &str) -> Result<(f64, f64), String> {
    let (a, b) = s
        .split_once("..")
        .ok_or_else(|| format!("expected FROM..TO (phases in [0, 1)), got {s:?}"))?;
    let parse = |x: &str| -> Result<f64, String> {
        let v: f64 = x.trim().parse().map_err(|_| format!("{x:?} is not a number"))?;
        if !(0.0..1.0).contains(&v) {
            return Err(format!("a cardiac phase is in [0, 1), got {v}"));
        }
        Ok(v)
    };
    let (a, b) = (parse(a)?, parse(b)?);
    if a == b {
        return Err(format!("the window {s:?} is empty"));
    }
    Ok((a, b))
}

/// The robot's tilt limit (deg) when the starts include severe ones.
pub const SEVERE_MAX_TILT_DEG: f64 = 80.0;
/// The test phantoms (1-12 train, 101-105 validation).
pub const TEST_SEEDS: &str = "106..120";

/// Acquire the A4C view in closed loop: the simulated robot places the probe (episode `i` on
/// volume `i mod n`, from the same initial poses as `eval-rl --seed S`), then every frame is
/// rendered, segmented, turned into the anatomical state, and the agent's greedy action moves the
/// probe, until K consecutive holds or T actions. Prints success and mean acquisition time per
/// deviation level, plane error and loop rate; logs every frame to an MCAP for Foxglove and
/// `usview replay`. With no other flag: shipped weights, test phantoms 106-120, phantom-like
/// starts, 15 episodes.
#[derive(clap::Args, Debug, serde::Serialize)]
#[command(group(clap::ArgGroup::new("anatomy").args(["phantom_seed", "phantom_seeds", "volume"])))]
pub struct Args {
    /// Drive the simulated robot (the only robot this build has; a real driver implements
    /// `acquire::Robot`).
    #[arg(long)]
    pub robot_sim: bool,
    /// Agent weights (config beside it) or a train-rl run folder.
    #[arg(long, default_value = DEFAULT_WEIGHTS)]
    pub weights: PathBuf,
    /// Perception: the segmentation model, or the ideal label slice. Default: seg when
    /// segmenter weights are shipped, else labels (with a note).
    #[arg(long, value_enum)]
    pub perception: Option<PerceptionKind>,
    /// Segmenter weights (default: weights/srg-yolo11n-seg.safetensors, else
    /// weights/yolo11n-seg.safetensors).
    #[arg(long)]
    pub seg_weights: Option<PathBuf>,
    /// Segmenter arithmetic: auto = bf16 (batch norm folded, channels-last) on CPUs with native
    /// bf16 (AVX-512 BF16 / AMX) or on CUDA, fp32 (folded) elsewhere; exact = as trained.
    #[arg(long, value_enum, default_value = "auto")]
    pub precision: crate::seg::Precision,
    /// Segmenter: smallest confidence of an instance the features count (Ultralytics' predict
    /// default 0.25).
    #[arg(long, default_value_t = 0.25)]
    pub seg_conf: f64,
    /// One generated phantom for every episode.
    #[arg(long)]
    pub phantom_seed: Option<u64>,
    /// Generated phantoms, episodes in turn: `A..B` (inclusive) or `A,B,C` (default: the test
    /// seeds 106..120).
    #[arg(long)]
    pub phantom_seeds: Option<String>,
    /// A NIfTI label volume (MM-WHS codes) for every episode.
    #[arg(long)]
    pub volume: Option<PathBuf>,
    /// Number of episodes.
    #[arg(long, default_value_t = 15)]
    pub episodes: usize,
    /// Initial pose: at the apical window, or also shifted in the skin plane (the paper's
    /// phantom trials).
    #[arg(long, value_enum, default_value = "phantom-like")]
    pub init: InitMode,
    /// Seed of the initial poses (as eval-rl's --seed), the speckle and the robot noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub start: super::StartArgs,
    /// When the agent's holds may end an episode. none: the paper's rule, K consecutive holds;
    /// perceived: a hold counts only on a view the perception shows as acquired (every c_in
    /// entity visible, |phi_all| <= 0.2), elsewhere the loop takes the agent's best move, so a
    /// mis-segmented partial view cannot end the episode (docs/acquire.md, "Session 20").
    #[arg(long, value_enum, default_value = "none")]
    pub stop_check: crate::acquire::StopCheck,
    /// Where the RV is perceived without the LV, assume an LV sliver of PX pixels (of a 256 x 256
    /// frame) beside it, so the state's areas are relative to it as ideal perception would give
    /// them: the segmenters do not report chambers under about 190 px, and the LV lies beside the
    /// RV, at or just past the plane's edge. Only the areas are assumed, not the position, and a
    /// view with an assumed LV is never an acquired one. 0: the paper's state as perceived.
    /// Default: 100 with a segmenter, 0 with --perception labels (ideal perception has no blind
    /// spot; docs/acquire.md, "Session 24").
    #[arg(long, value_name = "PX")]
    pub assume_lv_px: Option<f64>,
    /// Image size H = W (pixels). Default: the segmenter's input size (`model.imgsz` of its
    /// config, so the frame reaches the network without resampling), 256 with --perception labels.
    #[arg(long, value_name = "PX")]
    pub image_size: Option<usize>,
    /// Simulator config (its `[render]` table); built-in defaults when the default path is absent.
    #[arg(long, default_value = "configs/sim.toml")]
    pub config: PathBuf,
    /// Render the special-case difficulties (lung shadow, low contrast, dropout, ...).
    #[arg(long)]
    pub special_case: bool,
    /// Robot: time one motion takes to settle (ms).
    #[arg(long, default_value_t = SimRobotConfig::default().latency_ms)]
    pub latency_ms: f64,
    /// Robot: orientation error per motion, std dev per axis (deg).
    #[arg(long, default_value_t = SimRobotConfig::default().rot_noise_deg)]
    pub rot_noise_deg: f64,
    /// Robot: contact-point error per motion, std dev per skin axis (mm).
    #[arg(long, default_value_t = SimRobotConfig::default().pos_noise_mm)]
    pub pos_noise_mm: f64,
    /// Robot workspace: largest tilt of the beam axis from the window normal (deg). Default 80
    /// when the starts include severe ones (`--start-mix paper`, the default, or `--start-level
    /// severe`: their recovery swings the probe wide), else 45.
    #[arg(long)]
    pub max_tilt_deg: Option<f64>,
    /// Voxel size of generated phantoms (mm).
    #[arg(long, default_value_t = 1.0)]
    pub spacing_mm: f64,
    /// Cell of the coarse heart surface in /scene (mm).
    #[arg(long, default_value_t = 4.0)]
    pub scene_cell_mm: f64,
    #[command(flatten)]
    #[serde(flatten)]
    pub threads: super::args::LoopThreads,
    #[command(flatten)]
    #[serde(flatten)]
    pub device: super::args::DeviceArg,
    /// A beating heart at this rate (bpm): every frame shows the cardiac phase of its time on the
    /// simulated clock (docs/anatomy.md, "The beating heart"). A --volume is taken as end-diastole
    /// and animated with the typical normal heart's function (volume::deform). Absent: the still
    /// heart, exactly as without the flag.
    #[arg(long)]
    pub heart_rate: Option<f64>,
    /// With --heart-rate: the scanner's frame rate (Hz) of the simulated clock; a robot motion
    /// adds --latency-ms.
    #[arg(long, default_value_t = 30.0, requires = "heart_rate")]
    pub frame_rate: f64,
    /// With --heart-rate: ECG gating, as an echo scanner triggers on the R wave. `window` (the
    /// default) takes frames only on the end-diastolic plateau of each beat (`--gate-phases`),
    /// `ed` only at the R wave (one frame per beat), `none` at every frame period whatever the
    /// phase. The agent and its priors know the heart at end-diastole, so gated frames are the
    /// views they were made for; the price is waiting for the window (docs/anatomy.md).
    #[arg(long, value_enum, default_value = "window", requires = "heart_rate")]
    pub gate: Gate,
    /// With --gate window: the cardiac phases `FROM..TO` (resting cycle, 0 = end-diastole, 0.35 =
    /// end-systole; wraps past 1) in which frames are taken.
    #[arg(long, default_value = "0.97..0.05", value_parser = parse_phase_window, requires = "heart_rate")]
    pub gate_phases: (f64, f64),
    /// Run MCAP (default `runs/acquire-<UTC time>-<pid>.mcap`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write the results as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Also serve the run's topics live over the Foxglove WebSocket protocol on ADDR (HOST:PORT,
    /// default 127.0.0.1:8765; port 0 picks a free one): open ws://ADDR in a Foxglove app.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = DEFAULT_LIVE_ADDR)]
    pub live: Option<String>,
}

/// `runs/acquire-YYYYmmdd-HHMMSS-<pid>.mcap` (UTC), with `-2`, `-3`, ... if that exists: runs
/// started in the same second never share a file.
fn default_out() -> PathBuf {
    let [y, m, d, hh, mm, ss] = crate::util::utc_now();
    let base = format!(
        "runs/acquire-{y:04}{m:02}{d:02}-{hh:02}{mm:02}{ss:02}-{}",
        std::process::id()
    );
    (1..)
        .map(|k| match k {
            1 => PathBuf::from(format!("{base}.mcap")),
            k => PathBuf::from(format!("{base}-{k}.mcap")),
        })
        .find(|p| !p.exists())
        .expect("an unused name")
}

/// Mean acquisition time on the simulated clock of a beating-heart run.
fn mean_sim_time_s(records: &[EpisodeRecord]) -> Option<f64> {
    let t: Vec<f64> = records.iter().filter_map(|r| r.sim_time_s).collect();
    (!t.is_empty()).then(|| t.iter().sum::<f64>() / t.len() as f64)
}

/// The volumes of the run and a one-line description.
fn load_volumes(a: &Args) -> Result<(Vec<EnvVolume>, String)> {
    let rc = ReferenceConfig::default();
    if let Some(path) = &a.volume {
        let vol = crate::volume::load_label_nifti(path)?;
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let name = name.trim_end_matches(".gz").trim_end_matches(".nii").to_string();
        let cine = match a.heart_rate {
            // a real volume is end-diastole: the typical normal heart animates it (volume::deform)
            Some(_) => Some(Arc::new(
                crate::volume::deform::cine_of_volume(
                    &vol,
                    &crate::volume::cycle::CycleParams::typical(),
                    crate::volume::cine::CINE_PHASES,
                )
                .with_context(|| format!("{}: animating the volume for --heart-rate", path.display()))?,
            )),
            None => None,
        };
        let mut v = EnvVolume::new(name.clone(), None, vol, &rc).with_context(|| format!("{}", path.display()))?;
        let mut what = format!("volume {}", path.display());
        if let (Some(c), Some(bpm)) = (cine, a.heart_rate) {
            v = v.with_cine(c);
            what = format!("{what}, beating at {bpm} bpm (typical normal function)");
        }
        return Ok((vec![v], what));
    }
    let (seeds, what) = match (&a.phantom_seed, &a.phantom_seeds) {
        (Some(s), _) => (vec![*s], format!("phantom {s}")),
        (None, Some(spec)) => (util::parse_seeds(spec)?, format!("phantoms {spec}")),
        (None, None) => (util::parse_seeds(TEST_SEEDS)?, format!("test phantoms {TEST_SEEDS}")),
    };
    let pc = PhantomConfig {
        spacing_mm: a.spacing_mm,
        window_offset_mm: rc.window_offset_mm,
        ..Default::default()
    };
    pc.validate().context("bad phantom settings")?;
    // Only the phantoms the episodes visit.
    let seeds = &seeds[..seeds.len().min(a.episodes.max(1))];
    if let Some(bpm) = a.heart_rate {
        let vols = crate::mdp::beating_phantom_volumes(seeds, &pc, &rc, crate::volume::cine::CINE_PHASES)?;
        return Ok((vols, format!("{what}, beating at {bpm} bpm")));
    }
    Ok((phantom_volumes(seeds, &pc, &rc)?, what))
}

/// The perception asked for, or the default (seg when weights are shipped, else labels), and
/// what `--threads auto` measured on it (a segmenter on the CPU only: elsewhere 1 thread is kept).
/// `cores`: libtorch's own thread count, one per core.
fn make_perception(a: &Args, cores: usize) -> Result<(Box<dyn Perception>, Option<ThreadCalibration>)> {
    let seg_weights = a.seg_weights.clone().or_else(find_default_seg_weights);
    match (a.perception, seg_weights) {
        (Some(PerceptionKind::Labels), _) => Ok((Box::new(LabelsPerception), None)),
        (Some(PerceptionKind::Seg) | None, Some(w)) => {
            let device = a.device.resolve()?;
            let mut seg = SegPerception::load(&w, device, a.precision)?.with_conf(a.seg_conf);
            let auto = a.threads.threads == ThreadChoice::Auto && device == tch::Device::Cpu;
            let many = cores.clamp(1, AUTO_MAX_THREADS);
            let size = a.image_size.unwrap_or(seg.segmenter().config().imgsz);
            let mut calibration = (auto && many > 1)
                .then(|| seg.calibrate_threads(many, size))
                .transpose()
                .context("--threads auto: timing the segmenter")?;
            // `--precision auto` chose at one thread; at another count the paths' order may change.
            // Where it does, the count is timed again once with the new path (kept whatever it
            // says: one more round could only go back to the choice made at its count).
            if let Some(kept) = calibration.map(|c| c.chosen).filter(|&n| n > 1) {
                if let Some(before) = seg.follow_thread_count()? {
                    let now = seg.auto_path().unwrap_or("?");
                    println!("acquire: --precision auto: {now} at {kept} threads instead of {before} at one");
                    calibration = Some(
                        seg.calibrate_threads(many, size)
                            .context("--threads auto: timing the segmenter")?,
                    );
                }
            }
            Ok((Box::new(seg), calibration))
        }
        (Some(PerceptionKind::Seg), None) => bail!(
            "--perception seg: no segmenter weights ({} nor {}); train them with `usview train-seg`, pass \
             --seg-weights, or use --perception labels",
            DEFAULT_SEG_WEIGHTS[0],
            DEFAULT_SEG_WEIGHTS[1]
        ),
        (None, None) => {
            println!(
                "acquire: note: no segmenter weights ({} nor {}): using --perception labels (ideal perception)",
                DEFAULT_SEG_WEIGHTS[0], DEFAULT_SEG_WEIGHTS[1]
            );
            Ok((Box::new(LabelsPerception), None))
        }
    }
}

/// Refuse bad flags and outputs onto inputs before anything is loaded or written.
fn check_args(a: &Args) -> Result<()> {
    let mut inputs = crate::util::with_sidecars(&a.weights);
    if let Some(w) = &a.seg_weights {
        inputs.extend(crate::util::with_sidecars(w));
    }
    inputs.extend(a.volume.iter().cloned().chain([a.config.clone()]));
    crate::util::check_outputs(&[("--out", a.out.as_deref()), ("--json", a.json.as_deref())], &inputs)?;
    if !a.robot_sim {
        bail!("only the simulated robot is available: pass --robot-sim (a real arm plugs in behind acquire::Robot)");
    }
    if a.episodes == 0 {
        bail!("--episodes must be >= 1");
    }
    if !(a.scene_cell_mm.is_finite() && a.scene_cell_mm > 0.0) {
        bail!("--scene-cell-mm must be > 0, got {}", a.scene_cell_mm);
    }
    if let Some(px) = a.assume_lv_px {
        if !(px.is_finite() && (px == 0.0 || px >= 1.0)) {
            bail!("--assume-lv-px must be 0 (off) or at least 1 pixel, got {px}");
        }
    }
    if !(a.seg_conf.is_finite() && a.seg_conf > 0.0 && a.seg_conf < 1.0) {
        bail!("--seg-conf must be in (0, 1), got {}", a.seg_conf);
    }
    if !(a.frame_rate.is_finite() && (1.0..=1000.0).contains(&a.frame_rate)) {
        bail!("--frame-rate must be in [1, 1000] Hz, got {}", a.frame_rate);
    }
    Ok(())
}

/// The simulated robot: the flags, with the wide workspace severe starts need by default.
fn robot_config(a: &Args, filter: &rl::StartFilter) -> Result<SimRobotConfig> {
    let severe_starts = match filter.level {
        Some(l) => l == crate::anatomy::DeviationLevel::Severe,
        None => filter.mix == rl::StartMix::Paper,
    };
    let cfg = SimRobotConfig {
        latency_ms: a.latency_ms,
        rot_noise_deg: a.rot_noise_deg,
        pos_noise_mm: a.pos_noise_mm,
        max_tilt_deg: a.max_tilt_deg.unwrap_or(if severe_starts {
            SEVERE_MAX_TILT_DEG
        } else {
            SimRobotConfig::default().max_tilt_deg
        }),
        ..Default::default()
    };
    cfg.validate()?;
    Ok(cfg)
}

/// One line saying how the starts' deviation levels are chosen.
fn describe_levels(filter: &rl::StartFilter) -> String {
    match (filter.level, filter.mix) {
        (Some(l), _) => format!("{l} only"),
        (None, rl::StartMix::Paper) => "paper's level mix 2:7:6".to_string(),
        (None, rl::StartMix::Spec) => "levels as drawn".to_string(),
    }
}

/// Episode `i` on its volume: the initial pose, the reference, the render seed and the scene.
fn episode_spec(
    a: &Args,
    i: usize,
    (init, level): &(crate::mdp::Initial, DeviationLevel),
    v: &EnvVolume,
    geom: &SectorGeometry,
) -> EpisodeSpec {
    EpisodeSpec {
        start_level: Some(*level),
        episode: i,
        volume: v.name.clone(),
        phantom_seed: v.phantom_seed,
        initial: init.pose,
        window_normal: v.reference.pose.axis(2),
        reference: Some(v.reference.pose),
        render_seed: util::rng(a.seed, (2 << 40) + i as u64).random(),
        scene: Some(scene::episode_scene(
            &v.vol,
            Some(&v.reference.pose),
            geom,
            a.scene_cell_mm,
            0,
        )),
    }
}

/// The simulated clock of episode `i` on a beating heart: the probe is placed at a random moment
/// of the beat (no random draw without a heart rate).
fn episode_clock(a: &Args, i: usize, heart: Option<HeartRate>) -> Option<crate::acquire::SimClock> {
    heart.map(|h| {
        let beat = 60.0 / h.bpm;
        crate::acquire::SimClock {
            t_s: util::rng(a.seed, (4 << 40) + i as u64).random::<f64>() * beat,
            frame_period_s: 1.0 / a.frame_rate,
            motion_s: a.latency_ms / 1000.0,
            gate: match a.gate {
                Gate::None => None,
                Gate::Ed => Some(GateWindow::end_diastole(beat)),
                Gate::Window => Some(GateWindow::phases(h.bpm, a.gate_phases.0, a.gate_phases.1)),
            },
        }
    })
}

/// Run the episodes of `initials`: their records, and whether an interrupt ended the run early.
/// A failure in any stage (robot, image, perception, policy, log), or a panic, ends the run with
/// the MCAP finished and a `/log` line saying what failed, and is returned.
fn run_episodes(
    a: &Args,
    lp: &mut ClosedLoop<'_, SimRobot, RenderSource>,
    initials: &[(crate::mdp::Initial, DeviationLevel)],
    geom: &SectorGeometry,
    heart: Option<HeartRate>,
    out: &Path,
) -> Result<(Vec<EpisodeRecord>, bool)> {
    let volumes = lp.source.volumes().clone();
    let pb = util::progress(a.episodes as u64, "acquire");
    let mut records: Vec<EpisodeRecord> = Vec::new();
    for (i, init) in initials.iter().enumerate() {
        let spec = episode_spec(a, i, init, &volumes[init.0.volume], geom);
        lp.source.select(init.0.volume, spec.render_seed)?;
        lp.robot.reseed(util::rng(a.seed, (3 << 40) + i as u64));
        lp.set_sim_clock(episode_clock(a, i, heart));
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| lp.run_episode(&spec)))
            .unwrap_or_else(|p| Err(anyhow::anyhow!("internal error: {}", util::panic_message(&*p))));
        match outcome {
            Ok(Some(r)) => records.push(r),
            Ok(None) => {
                pb.finish_and_clear();
                return Ok((records, true));
            }
            Err(e) => {
                pb.finish_and_clear();
                let logged = lp
                    .log_line(Level::Error, format!("episode {i} failed: {e:#}"))
                    .and_then(|_| lp.finish_log());
                if !records.is_empty() {
                    println!("{}", AcquireSummary::of(&records, None).table());
                }
                return Err(match logged {
                    Ok(_) => e.context(format!(
                        "episode {i} of {}: the run log {} is finished, its last /log line says what failed",
                        a.episodes,
                        out.display()
                    )),
                    // the log itself failed (a full disk): its error names the partial file
                    Err(_) => e.context(format!("episode {i} of {}", a.episodes)),
                });
            }
        }
        let ok = records.iter().filter(|r| r.success).count();
        pb.set_prefix(format!("success {ok}/{}", records.len()));
        pb.inc(1);
        if util::interrupted() {
            pb.finish_and_clear();
            lp.log_line(Level::Warning, format!("interrupted after {} episodes", records.len()))?;
            return Ok((records, true));
        }
    }
    pb.finish_and_clear();
    Ok((records, false))
}

/// What `--json` adds to the summary: how the run was set up.
struct RunSetup<'s> {
    detail: &'s str,
    anatomy: &'s str,
    agent_init_max_deg: f64,
    filter: &'s rl::StartFilter,
    robot: SimRobotConfig,
    out: &'s Path,
    interrupted: bool,
    writer_ms_per_frame: Option<f64>,
    threads: usize,
    threads_auto: Option<ThreadCalibration>,
    threads_rechecks: Vec<ThreadRecheck>,
}

fn write_json(a: &Args, path: &Path, summary: &AcquireSummary, records: &[EpisodeRecord], s: &RunSetup) -> Result<()> {
    let setup = AcquireSetup {
        anatomy: s.anatomy,
        frame_rate_hz: a.heart_rate.map(|_| a.frame_rate),
        gate: a.heart_rate.map(|_| a.gate),
        gate_phases: (a.heart_rate.is_some() && a.gate == Gate::Window).then_some(a.gate_phases),
        heart_rate_bpm: a.heart_rate,
        image_size: a.image_size.unwrap_or(DEFAULT_IMAGE_SIZE),
        init: a.init.name(),
        init_max_deg: a.start.init_max_deg.unwrap_or(s.agent_init_max_deg),
        interrupted: s.interrupted,
        log_writer_ms_per_frame: s.writer_ms_per_frame,
        mean_sim_time_s: mean_sim_time_s(records),
        out: s.out,
        perception: s.detail,
        robot: s.robot,
        seed: a.seed,
        start_level: s.filter.level.map(|l| l.name()),
        start_mix: s.filter.level.is_none().then(|| s.filter.mix.name()),
        threads: s.threads,
        threads_auto: s.threads_auto,
        threads_rechecks: &s.threads_rechecks,
        weights: &a.weights,
    };
    let out = AcquireJson {
        episode_results: records,
        setup,
        summary,
    };
    util::write_json(path, &out)
}

/// The `--json` file of `acquire`: the summary at the top level, the setup and every episode.
#[derive(serde::Serialize)]
struct AcquireJson<'a> {
    /// Every episode's record, in episode order.
    episode_results: &'a [EpisodeRecord],
    /// How the run was set up.
    setup: AcquireSetup<'a>,
    /// The acquisition summary (its keys at the top level).
    #[serde(flatten)]
    summary: &'a AcquireSummary,
}

/// The `setup` object of `acquire --json`.
#[derive(serde::Serialize)]
struct AcquireSetup<'a> {
    /// What the perception saw anatomy through (labels or the segmenter's classes).
    anatomy: &'a str,
    /// Simulated frame rate (Hz) of a beating heart; `null` for a still one.
    frame_rate_hz: Option<f64>,
    /// ECG gating of a beating heart; `null` for a still one.
    gate: Option<Gate>,
    /// The gating window `[from, to]` in cardiac phase, with `--gate window`.
    gate_phases: Option<(f64, f64)>,
    /// The heart rate (`null`: a still heart).
    heart_rate_bpm: Option<f64>,
    /// Image size H = W (pixels).
    image_size: usize,
    /// Initial-view mode (`--init`).
    init: &'a str,
    /// Largest initial rotation from the reference (deg).
    init_max_deg: f64,
    /// Whether Ctrl-C cut the run short.
    interrupted: bool,
    /// Mean time the run logger took per frame (ms); `null` without a log.
    log_writer_ms_per_frame: Option<f64>,
    /// Mean simulated time of an episode (s); `null` for a still heart.
    mean_sim_time_s: Option<f64>,
    /// The run log MCAP.
    out: &'a Path,
    /// The perception, in words.
    perception: &'a str,
    /// The simulated robot's settings.
    robot: SimRobotConfig,
    /// Seed of the initial views.
    seed: u64,
    /// The deviation level every start was drawn at (`null` with a mix).
    start_level: Option<&'a str>,
    /// The mix of start levels (`null` with one level).
    start_mix: Option<&'a str>,
    /// libtorch intra-op threads the loop started with (`threads_rechecks`: later choices).
    threads: usize,
    /// What `--threads auto` measured (`null` with a count given, or without a segmenter on the CPU).
    threads_auto: Option<ThreadCalibration>,
    /// The re-checks of `--threads auto` during the run (a sustained slowdown times the counts again).
    threads_rechecks: &'a [ThreadRecheck],
    /// The agent's weights.
    weights: &'a Path,
}

/// `--image-size` without a segmenter to follow.
const DEFAULT_IMAGE_SIZE: usize = 256;

/// `--assume-lv-px` when not given: the segmenters' blind spot is bridged, ideal perception has none.
fn default_assume_lv_px(kind: PerceptionKind) -> f64 {
    match kind {
        PerceptionKind::Seg => 100.0,
        PerceptionKind::Labels => 0.0,
    }
}

pub fn run(mut a: Args) -> Result<()> {
    check_args(&a)?;
    // libtorch's own count (one per core), read before any is set
    let cores = usize::try_from(tch::get_num_threads()).unwrap_or(1);
    a.threads.apply()?;
    if let Some(px) = a.image_size {
        SectorGeometry::with_size(px, px).validate().context("--image-size")?;
    }
    // the live server before the work: a port in use fails at once
    let live = a.live.as_deref().map(start_live).transpose()?;
    let filter = a.start.filter(rl::StartMix::Paper)?;
    let robot_cfg = robot_config(&a, &filter)?;
    let heart = a.heart_rate.map(HeartRate::new).transpose()?;
    let render = super::args::load_render_config(&a.config, a.special_case, "acquire")?;
    let (agent, agent_cfg) = rl::load_agent(&a.weights).with_context(|| {
        format!("the agent (train one with `usview train-rl` and copy its best.safetensors/.toml to {DEFAULT_WEIGHTS}, or pass --weights)")
    })?;
    let (perception, threads_auto) = make_perception(&a, cores)?;
    // resolved before the args are logged, as --assume-lv-px below
    let size = *a
        .image_size
        .get_or_insert(perception.input_size().unwrap_or(DEFAULT_IMAGE_SIZE));
    let geom = SectorGeometry::with_size(size, size);
    geom.validate().context("--image-size")?;
    let threads = match (a.threads.threads, threads_auto) {
        (ThreadChoice::Fixed(n), _) => n,
        (ThreadChoice::Auto, Some(c)) => c.chosen,
        (ThreadChoice::Auto, None) => 1,
    };
    if let Some(c) = threads_auto {
        println!("acquire: --threads auto: {c}");
    }
    // resolved before the args are logged, so replay applies what the run did
    a.assume_lv_px = Some(
        a.assume_lv_px
            .unwrap_or_else(|| default_assume_lv_px(perception.kind())),
    );
    util::install_ctrlc();
    let t_setup = std::time::Instant::now();
    let (volumes, anatomy) = load_volumes(&a)?;
    let volumes: Arc<[EnvVolume]> = volumes.into();
    let priors = Arc::new(agent_cfg.priors.clone());
    let mut starts = EvalSet::with_starts(
        volumes.clone(),
        priors,
        &agent_cfg.env,
        a.init,
        a.episodes,
        a.seed,
        &filter,
    )?;
    let levels = starts.initial_levels();
    let initials: Vec<_> = starts.initials.into_iter().zip(levels).collect();
    let out = a.out.clone().unwrap_or_else(default_out);
    let settings = LoopSettings {
        env: agent_cfg.env,
        priors: agent_cfg.priors.clone(),
        special_case: render.special_case,
        stop_check: a.stop_check,
        assume_lv_px: a.assume_lv_px.filter(|&px| px > 0.0),
    };
    let config = serde_json::json!({
        "args": &a,
        "weights": a.weights,
        "perception": perception.kind(),
        "perception_detail": perception.describe(),
        "seg_auto_path": perception.auto_path(),
        "threads": threads,
        "threads_auto": threads_auto,
        "seg_weights": a.seg_weights.clone().or_else(find_default_seg_weights),
        "agent": &agent_cfg,
        "robot": robot_cfg,
        "render": &render,
        "volumes": volumes.iter().map(|v| &v.name).collect::<Vec<_>>(),
        "anatomy": anatomy,
    });
    let meta = UsviewMetadata::new("acquire", geom, config);
    let logger = RunLogger::spawn_live(LogWriter::create(&out, &meta)?, live)?;
    let robot = SimRobot::new(robot_cfg, util::rng(a.seed, 1 << 40))?;
    let source = RenderSource::new(geom, render, volumes.clone())?
        .with_heart_rate(heart)
        .on_libtorch_threads();
    let detail = perception.describe();
    let mut lp = ClosedLoop::new(robot, source, perception, &agent, settings, Some(logger))?;
    print_plan(
        &a,
        &anatomy,
        &filter,
        &robot_cfg,
        &agent_cfg,
        &detail,
        &geom,
        t_setup.elapsed().as_secs_f64(),
    );
    let (records, interrupted) = run_episodes(&a, &mut lp, &initials, &geom, heart, &out)?;
    let totals = lp.totals();
    let threads_rechecks = lp.perception().thread_rechecks().to_vec();
    for r in &threads_rechecks {
        let line = format!(
            "--threads auto: after frame {} the segmenter took {:.0} ms against {:.0} ms calibrated (another job on the \
             cores?); timed again: {}",
            r.frame, r.ms, r.calibrated_ms, r.calibration
        );
        println!("acquire: {line}");
        lp.log_line(Level::Warning, line)?;
    }
    let write = lp.finish_log()?;
    let frame_ms = (totals.frames > 0).then(|| totals.stages.scaled(1.0 / totals.frames as f64));
    let summary = AcquireSummary::of(&records, frame_ms);
    println!("{}", summary.table());
    let writer_ms_per_frame = write.as_ref().map(|w| 1e3 * w.frame_secs / w.frames.max(1) as f64);
    if let Some(w) = &write {
        println!(
            "acquire: run log {} ({} messages, {} frames; the writer thread took {:.2} ms per frame beside the loop)",
            out.display(),
            w.write.messages,
            totals.frames,
            writer_ms_per_frame.unwrap_or(0.0)
        );
    }
    if let Some(j) = &a.json {
        let setup = RunSetup {
            detail: &detail,
            anatomy: &anatomy,
            agent_init_max_deg: agent_cfg.env.init_max_deg,
            filter: &filter,
            robot: robot_cfg,
            out: &out,
            interrupted,
            writer_ms_per_frame,
            threads,
            threads_auto,
            threads_rechecks,
        };
        write_json(&a, j, &summary, &records, &setup)?;
    }
    if interrupted {
        bail!(
            "interrupted after {} of {} episodes ({} is finished and readable)",
            records.len(),
            a.episodes,
            out.display()
        );
    }
    Ok(())
}

/// The live WebSocket server on `addr`, started before any work so that a port in use fails at
/// once.
fn start_live(addr: &str) -> Result<LiveServer> {
    let l = LiveServer::start(addr)?;
    println!(
        "acquire: live on {} (Foxglove: Open connection -> Foxglove WebSocket)",
        l.url()
    );
    Ok(l)
}

/// The two lines that say what the run is about to do.
#[allow(clippy::too_many_arguments)]
fn print_plan(
    a: &Args,
    anatomy: &str,
    filter: &rl::StartFilter,
    robot_cfg: &SimRobotConfig,
    agent_cfg: &rl::AgentConfig,
    detail: &str,
    geom: &SectorGeometry,
    setup_s: f64,
) {
    println!(
        "acquire: {} episodes on {anatomy} ({} starts, {}, seed {}), simulated robot (latency {} ms, noise {} deg / {} mm, \
         max tilt {} deg)",
        a.episodes,
        a.init.name(),
        describe_levels(filter),
        a.seed,
        robot_cfg.latency_ms,
        robot_cfg.rot_noise_deg,
        robot_cfg.pos_noise_mm,
        robot_cfg.max_tilt_deg
    );
    let state = match a.assume_lv_px.filter(|&px| px > 0.0) {
        Some(px) => format!("the paper's, with an LV of {px} px assumed where the RV shows alone"),
        None => "the paper's".into(),
    };
    println!(
        "acquire: agent {} (T = {}, K = {}, delta {} deg), perception {detail}, state {state}, {}x{} frames; setup {:.1} s",
        a.weights.display(),
        agent_cfg.env.horizon,
        agent_cfg.env.stop_holds,
        agent_cfg.env.delta_deg,
        geom.width,
        geom.height,
        setup_s
    );
}
