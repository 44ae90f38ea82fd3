//! `usview simulate`: render views of label volumes (generated phantoms or NIfTI files) into a
//! dataset MCAP: B-mode image, ground-truth class map, outlines, probe pose and a sample record.
use crate::anatomy::{a4c, to_class_map, FeatureConfig, NUM_CLASSES};
use crate::logs::polygon::{self, PolygonOptions};
use crate::logs::{self, topics, LogWriter, SampleRecord, Stamp, UsviewMetadata, ViewKind, WriterOptions};
use crate::sim::{ProbePose, Renderer, SectorGeometry, Slicer};
use crate::util;
use crate::volume::phantom::{self, PhantomConfig};
use crate::volume::reference::{reference_a4c, ReferenceConfig};
use crate::volume::LabelVolume;
use anyhow::{bail, Context, Result};
use nalgebra::UnitQuaternion;
use rand::RngExt;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// Which views to draw (`--views`).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Views {
    /// Reference A4C pose composed with a random rotation of at most 3 deg.
    A4c,
    /// Reference pose composed with a random rotation of at most 30 deg.
    NearA4c,
    /// Uniformly random orientation about the apical window, redrawn until at least 2 of
    /// LV/RV/LA/RA are visible (spec §6).
    Random,
}

impl Views {
    fn kind(self) -> ViewKind {
        match self {
            Views::A4c => ViewKind::A4c,
            Views::NearA4c => ViewKind::NearA4c,
            Views::Random => ViewKind::Random,
        }
    }
    fn default_max_angle_deg(self) -> f64 {
        match self {
            Views::A4c => 3.0,
            Views::NearA4c => 30.0,
            Views::Random => 180.0,
        }
    }
}

/// Render a dataset of B-mode views with ground truth into an MCAP file.
///
/// Per sample (k = 0, 1, ...): volume k mod (number of volumes), a pose drawn for `--views`, the
/// label slice (-> /us/labels, 0 background / 1 + class id, and /us/labels_rgb in the class
/// colours), the rendered image (-> /us/image),
/// the outlines (/us/annotations), /tf + /probe/pose, and the /dataset/sample record. Everything
/// random comes from `--seed` and k: the same command gives a byte-identical file.
#[derive(clap::Args, Debug, serde::Serialize)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["phantom_seeds", "volumes"])))]
pub struct Args {
    /// Generated phantoms: a range `A..B` (inclusive) or a list `A,B,C`.
    #[arg(long)]
    pub phantom_seeds: Option<String>,
    /// A folder of NIfTI label volumes (*.nii, *.nii.gz; MM-WHS label codes).
    #[arg(long)]
    pub volumes: Option<PathBuf>,
    /// Which views to draw.
    #[arg(long, value_enum)]
    pub views: Views,
    /// Number of samples.
    #[arg(long)]
    pub count: usize,
    /// Special-case difficulties (lung shadow, low contrast, dropout, clutter, gain): at least
    /// one per frame.
    #[arg(long)]
    pub special_case: bool,
    /// Seed of every random choice (poses, speckle, artifacts).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Image size (H = W) in pixels.
    #[arg(long, default_value_t = 256)]
    pub size: usize,
    /// Largest rotation from the reference pose (deg); default 3 for a4c, 30 for near-a4c,
    /// 180 (any orientation) for random.
    #[arg(long)]
    pub max_angle_deg: Option<f64>,
    /// Shift the probe origin in the skin plane by up to this (mm; area-uniform in the disc, as the
    /// `phantom-like` starts of `eval-rl` and `acquire`): views through a neighbouring window.
    #[arg(long, default_value_t = 0.0)]
    #[serde(skip_serializing_if = "is_zero")]
    pub shift_mm: f64,
    /// Keep only views where some chamber of LV/RV/LA/RA shows `MIN..MAX` pixels (of a 256 x 256
    /// frame; scaled with `--size`), redrawing the rest: slivers at the sector edge, the partial
    /// views of hard starts that plain sampling almost never gives (docs/acquire.md, "Session 21").
    /// Applies to every `--views` kind; for random views on top of the two visible chambers.
    #[arg(long, value_name = "MIN..MAX")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub small_chamber_px: Option<String>,
    /// A beating heart at this rate (bpm): sample k shows the cardiac phase of its time stamp,
    /// k / 10 s, and records it; --volumes are taken as end-diastole and animated with the typical
    /// normal heart's function (volume::deform). Absent: the still heart, byte for byte as before.
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heart_rate: Option<f64>,
    /// Simulator config (its `[render]` table); the built-in defaults when the default path is absent.
    #[arg(long, default_value = "configs/sim.toml")]
    pub config: PathBuf,
    /// Voxel size of generated phantoms (mm).
    #[arg(long, default_value_t = 1.0)]
    pub spacing_mm: f64,
    /// Close a chunk (survives a crash) every this many messages.
    #[arg(long, default_value_t = 64)]
    pub flush_every: usize,
    /// Output MCAP.
    #[arg(long)]
    pub out: PathBuf,
    /// Write a JSON summary here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Time between samples on the dataset's clock (their log times).
const SAMPLE_PERIOD_NS: u64 = 100_000_000;

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

/// A volume with its reference A4C geometry (and its cine when the heart beats).
pub type SimVolume = crate::mdp::EnvVolume;

use crate::util::random_axis;

/// Uniform random rotation (Shoemake).
fn random_rotation(rng: &mut util::Rng) -> UnitQuaternion<f64> {
    let (u1, u2, u3): (f64, f64, f64) = (rng.random(), rng.random(), rng.random());
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let t = std::f64::consts::TAU;
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        b * (t * u3).cos(),
        a * (t * u2).sin(),
        a * (t * u2).cos(),
        b * (t * u3).sin(),
    ))
}

/// `reference` composed (in the probe frame, pivoting about the probe origin) with a rotation
/// about a uniform random axis by an angle uniform in `[0, max_angle_rad]`.
pub fn perturbed_pose(reference: &ProbePose, max_angle_rad: f64, rng: &mut util::Rng) -> ProbePose {
    let axis = random_axis(rng);
    let angle = rng.random_range(0.0..=max_angle_rad.max(0.0));
    let mut iso = reference.world_from_probe;
    iso.rotation *= UnitQuaternion::from_axis_angle(&axis, angle);
    ProbePose::new(iso)
}

/// A pixel-count window `[min, max)` for one chamber of `c_in` (`--small-chamber-px`).
#[derive(Debug, Clone, Copy, PartialEq)]
struct SmallChamber {
    min_px: f64,
    max_px: f64,
}

impl SmallChamber {
    /// Parse `MIN..MAX` (pixels of a 256 x 256 frame) and scale it to a frame of `area_scale`.
    fn parse(s: &str, area_scale: f64) -> Result<Self> {
        let (lo, hi) = s
            .split_once("..")
            .with_context(|| format!("--small-chamber-px: expected MIN..MAX, got {s:?}"))?;
        let num = |t: &str| -> Result<f64> {
            t.trim()
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite() && *x >= 0.0)
                .with_context(|| format!("--small-chamber-px: {t:?} is not a pixel count >= 0"))
        };
        let (lo, hi) = (num(lo)?, num(hi)?);
        if hi <= lo {
            bail!("--small-chamber-px: empty window {s:?} (MAX must exceed MIN)");
        }
        Ok(Self {
            min_px: lo * area_scale,
            max_px: hi * area_scale,
        })
    }

    /// Whether some chamber of `c_in` has a pixel count in the window (`counts`: [`class_counts`]).
    fn holds(&self, counts: &[usize; 256]) -> bool {
        a4c::C_IN.iter().any(|e| {
            let n = counts[e.code() as usize] as f64;
            n >= self.min_px && n < self.max_px
        })
    }
}

/// Pixels per class code of a class map.
fn class_counts(map: &[u8]) -> [usize; 256] {
    let mut counts = [0usize; 256];
    for &c in map {
        counts[c as usize] += 1;
    }
    counts
}

/// Entities of `c_in` with at least `threshold_px` pixels in `counts` ([`class_counts`]).
fn visible_of(counts: &[usize; 256], threshold_px: f64) -> impl Iterator<Item = &'static str> + '_ {
    a4c::C_IN
        .iter()
        .filter(move |e| counts[e.code() as usize] as f64 >= threshold_px)
        .map(|e| e.name())
}

/// Entities of `c_in` visible in a class map (pixel count >= the spec §3 threshold).
fn visible_in(map: &[u8], threshold_px: f64) -> Vec<&'static str> {
    visible_of(&class_counts(map), threshold_px).collect()
}

/// `pose` with its origin moved in the skin plane of `reference` (its x and y axes) to a point
/// area-uniform in the disc of radius `shift_mm` (the draw of `ProbeEnv::draw_initial`).
pub fn shifted_pose(pose: &ProbePose, reference: &ProbePose, shift_mm: f64, rng: &mut util::Rng) -> ProbePose {
    let r = shift_mm * rng.random_range(0.0f64..=1.0).sqrt();
    let a = rng.random_range(0.0..std::f64::consts::TAU);
    let mut iso = pose.world_from_probe;
    iso.translation.vector += reference.axis(0) * (r * a.cos()) + reference.axis(1) * (r * a.sin());
    ProbePose::new(iso)
}

/// Most redraws of a random view before giving up on a volume.
const MAX_RANDOM_TRIES: usize = 20_000;

/// Draw the pose of one sample; for random views, redraw until at least 2 of `c_in` are visible.
/// Returns the pose, the class map of its label slice and the number of draws.
/// How the poses of a dataset are drawn.
#[derive(Debug, Clone, Copy)]
struct ViewDraw {
    views: Views,
    max_angle_rad: f64,
    shift_mm: f64,
    small: Option<SmallChamber>,
}

fn draw_view(
    v: &SimVolume,
    vol: &LabelVolume,
    how: ViewDraw,
    slicer: &Slicer,
    threshold_px: f64,
    rng: &mut util::Rng,
) -> Result<(ProbePose, Vec<u8>, usize)> {
    let ViewDraw {
        views,
        max_angle_rad,
        shift_mm,
        small,
    } = how;
    let g = slicer.geometry();
    let mut map = vec![0u8; g.height * g.width];
    for tries in 1..=MAX_RANDOM_TRIES {
        let pose = match views {
            Views::Random if max_angle_rad >= std::f64::consts::PI => {
                let mut iso = v.reference.pose.world_from_probe;
                iso.rotation = random_rotation(rng);
                ProbePose::new(iso)
            }
            _ => perturbed_pose(&v.reference.pose, max_angle_rad, rng),
        };
        // no draw (and no `shift_mm` in the metadata) without a shift: the datasets of earlier
        // versions stay byte-identical
        let pose = if shift_mm > 0.0 {
            shifted_pose(&pose, &v.reference.pose, shift_mm, rng)
        } else {
            pose
        };
        slicer.slice_into(vol, &pose, &mut map);
        to_class_map(&mut map);
        // without either test every draw is kept; with one or both, one histogram serves them
        let random = views == Views::Random;
        let accept = (!random && small.is_none()) || {
            let c = class_counts(&map);
            (!random || visible_of(&c, threshold_px).count() >= 2) && small.is_none_or(|s| s.holds(&c))
        };
        if accept {
            return Ok((pose, map, tries));
        }
    }
    let what = match (views, small) {
        (Views::Random, None) => "with 2 of LV/RV/LA/RA visible".to_string(),
        (Views::Random, Some(_)) => "with 2 of LV/RV/LA/RA visible and one chamber in --small-chamber-px".to_string(),
        _ => "with a chamber in --small-chamber-px".to_string(),
    };
    bail!("{}: no view {what} in {MAX_RANDOM_TRIES} draws", v.name)
}

/// One rendered sample, ready to write.
struct Sample {
    pose: ProbePose,
    image: Vec<u8>,
    labels: Vec<u8>,
    outlines: Vec<(usize, polygon::Polygon)>,
    record: SampleRecord,
    tries: usize,
}

fn load_volumes(a: &Args, n_needed: usize) -> Result<Vec<SimVolume>> {
    let rcfg = ReferenceConfig::default();
    let reference = |name: &str, vol: &LabelVolume| {
        reference_a4c(vol, &rcfg).with_context(|| format!("{name}: placing the reference A4C pose"))
    };
    let mut out = Vec::new();
    if let Some(spec) = &a.phantom_seeds {
        let seeds = util::parse_seeds(spec)?;
        let pcfg = PhantomConfig {
            spacing_mm: a.spacing_mm,
            window_offset_mm: rcfg.window_offset_mm,
            ..Default::default()
        };
        pcfg.validate().context("bad phantom settings")?;
        let seeds = &seeds[..seeds.len().min(n_needed.max(1))];
        let pb = util::progress(seeds.len() as u64, "phantoms");
        for &s in seeds {
            let vol = phantom::generate(s, &pcfg);
            let name = format!("phantom-{s}");
            let reference = reference(&name, &vol)?;
            let mut v = SimVolume {
                name,
                phantom_seed: Some(s),
                vol,
                reference,
                cine: None,
            };
            if a.heart_rate.is_some() {
                v.cine = Some(std::sync::Arc::new(crate::volume::cine::Cine::of_phantom(
                    s,
                    &pcfg,
                    crate::volume::cine::CINE_PHASES,
                )));
            }
            out.push(v);
            pb.inc(1);
        }
        pb.finish_and_clear();
    } else if let Some(dir) = &a.volumes {
        let rd = std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))?;
        let mut files: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                let n = p
                    .file_name()
                    .map(|n| n.to_string_lossy().to_ascii_lowercase())
                    .unwrap_or_default();
                n.ends_with(".nii") || n.ends_with(".nii.gz")
            })
            .collect();
        files.sort();
        if files.is_empty() {
            bail!("{}: no .nii or .nii.gz volumes", dir.display());
        }
        files.truncate(n_needed.max(1));
        let pb = util::progress(files.len() as u64, "volumes");
        for f in &files {
            let vol = crate::volume::nifti::load_label_nifti(f)?;
            let name = f
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let name = name.trim_end_matches(".gz").trim_end_matches(".nii").to_string();
            let reference = reference(&name, &vol)?;
            // a real volume is end-diastole: the typical normal heart animates it (volume::deform)
            let cine = match a.heart_rate {
                Some(_) => Some(std::sync::Arc::new(
                    crate::volume::deform::cine_of_volume(
                        &vol,
                        &crate::volume::cycle::CycleParams::typical(),
                        crate::volume::cine::CINE_PHASES,
                    )
                    .with_context(|| format!("{}: animating the volume for --heart-rate", f.display()))?,
                )),
                None => None,
            };
            out.push(SimVolume {
                name,
                phantom_seed: None,
                vol,
                reference,
                cine,
            });
            pb.inc(1);
        }
        pb.finish_and_clear();
    }
    Ok(out)
}

/// Refuse bad flags and outputs onto inputs; the largest rotation (deg) and the heart rate.
fn check_args(a: &Args) -> Result<(f64, Option<crate::volume::cycle::HeartRate>, Option<SmallChamber>)> {
    let mut inputs = vec![a.config.clone()];
    if let Some(dir) = &a.volumes {
        if let Ok(rd) = std::fs::read_dir(dir) {
            inputs.extend(rd.filter_map(|e| e.ok().map(|e| e.path())));
        }
    }
    crate::util::check_outputs(
        &[("--out", Some(a.out.as_path())), ("--json", a.json.as_deref())],
        &inputs,
    )?;
    if a.count == 0 {
        bail!("--count must be at least 1");
    }
    let max_angle_deg = a.max_angle_deg.unwrap_or(a.views.default_max_angle_deg());
    if !(max_angle_deg.is_finite() && (0.0..=180.0).contains(&max_angle_deg)) {
        bail!("--max-angle-deg must be in [0, 180], got {max_angle_deg}");
    }
    if !(a.shift_mm.is_finite() && (0.0..=50.0).contains(&a.shift_mm)) {
        bail!("--shift-mm must be in [0, 50], got {}", a.shift_mm);
    }
    let heart = a.heart_rate.map(crate::volume::cycle::HeartRate::new).transpose()?;
    let area_scale = SectorGeometry::with_size(a.size, a.size).area_scale();
    let small = a
        .small_chamber_px
        .as_deref()
        .map(|s| SmallChamber::parse(s, area_scale))
        .transpose()?;
    Ok((max_angle_deg, heart, small))
}

/// Renders sample `k` of a dataset (in parallel: one renderer per worker thread).
struct SampleMaker<'a> {
    a: &'a Args,
    volumes: &'a [SimVolume],
    geom: SectorGeometry,
    slicer: Slicer,
    pool: Vec<Mutex<Renderer>>,
    how: ViewDraw,
    threshold_px: f64,
    special_case: bool,
    heart: Option<crate::volume::cycle::HeartRate>,
}

impl SampleMaker<'_> {
    fn make(&self, k: usize) -> Result<Sample> {
        let (a, geom) = (self.a, self.geom);
        let v = &self.volumes[k % self.volumes.len()];
        // a beating heart: the phase of the sample's time stamp (10 per second)
        let phase = self
            .heart
            .map(|h| h.phase_at(k as f64 * SAMPLE_PERIOD_NS as f64 * 1e-9));
        let vol = v.at_phase(phase);
        let mut rng = util::rng(a.seed, k as u64);
        let (pose, labels, tries) = draw_view(v, vol, self.how, &self.slicer, self.threshold_px, &mut rng)?;
        let render_seed: u64 = rng.random();
        let mut image = vec![0u8; geom.height * geom.width];
        let slot = rayon::current_thread_index().unwrap_or(0) % self.pool.len();
        let artifacts = {
            let mut r = self.pool[slot].lock().unwrap_or_else(|p| p.into_inner());
            r.render_with_artifacts(vol, &pose, render_seed, &mut image)
        };
        let outlines = polygon::class_polygons(
            &labels,
            geom.width,
            geom.height,
            NUM_CLASSES,
            &PolygonOptions::default(),
        );
        let r = &v.reference.pose;
        let record = SampleRecord {
            index: u32::try_from(k).context("more than 2^32 samples")?,
            phantom_seed: v.phantom_seed,
            volume: v.name.clone(),
            view: a.views.kind(),
            pose_mm_xyzw: pose.to_array(),
            angle_from_reference_deg: pose.angle_to(r).to_degrees(),
            plane_angle_from_reference_deg: pose.plane_angle_to(r).to_degrees(),
            in_plane_angle_from_reference_deg: pose.in_plane_angle_to(r).to_degrees(),
            render_seed,
            special_case: self.special_case,
            artifacts: serde_json::to_value(artifacts)?,
            visible: visible_in(&labels, self.threshold_px)
                .into_iter()
                .map(String::from)
                .collect(),
            source: None,
            cardiac_phase: phase,
        };
        Ok(Sample {
            pose,
            image,
            labels,
            outlines,
            record,
            tries,
        })
    }
}

/// Write one sample as a frame: image, labels (ids and colours), outlines, pose, record.
fn write_sample(w: &mut LogWriter, geom: &SectorGeometry, s: &Sample) -> Result<()> {
    let st = Stamp::periodic(s.record.index, SAMPLE_PERIOD_NS);
    w.write_mono8(topics::US_IMAGE, st, geom.width, geom.height, &s.image)?;
    w.write_mono8(topics::US_LABELS, st, geom.width, geom.height, &s.labels)?;
    w.write_proto(
        topics::US_LABELS_RGB,
        st,
        &logs::label_rgb_image(st.log_time_ns, geom.width as u32, geom.height as u32, &s.labels),
    )?;
    w.write_proto(
        topics::US_ANNOTATIONS,
        st,
        &logs::mask_outlines(st.log_time_ns, &s.outlines),
    )?;
    w.write_pose(st, &s.pose)?;
    w.write_sample(st, &s.record)?;
    Ok(())
}

/// What the written samples were like.
#[derive(Debug, Default)]
struct Tally {
    written: usize,
    tries: usize,
    visible_all: usize,
    with_artifacts: usize,
    interrupted: bool,
}

impl Tally {
    fn add(&mut self, s: &Sample) {
        self.written += 1;
        self.tries += s.tries;
        self.visible_all += usize::from(s.record.visible.len() == a4c::C_IN.len());
        self.with_artifacts += usize::from(s.record.artifacts.as_object().is_some_and(|o| {
            o.iter()
                .any(|(k, v)| k != "dropout_side" && v.as_f64().is_some_and(|x| x != 0.0))
        }));
    }
}

pub fn run(a: Args) -> Result<()> {
    let (max_angle_deg, heart, small) = check_args(&a)?;
    let geom = SectorGeometry::with_size(a.size, a.size);
    geom.validate().context("--size")?;
    let rcfg = super::args::load_render_config(&a.config, a.special_case, "simulate")?;
    let renderer = Renderer::new(geom, rcfg.clone())?;
    util::install_ctrlc();
    let t0 = std::time::Instant::now();
    let volumes = load_volumes(&a, a.count)?;
    let threshold_px = FeatureConfig::default().min_visible_px * geom.area_scale();
    let config = serde_json::json!({
        "args": &a,
        "max_angle_deg": max_angle_deg,
        "render": &rcfg,
        "phantom": PhantomConfig { spacing_mm: a.spacing_mm, ..Default::default() },
        "reference": ReferenceConfig::default(),
        "volumes": volumes.iter().map(|v| &v.name).collect::<Vec<_>>(),
        "min_visible_px": threshold_px,
    });
    let meta = UsviewMetadata::new("simulate", geom, config);
    let opts = WriterOptions {
        flush_every_messages: a.flush_every.max(1),
        ..Default::default()
    };
    let mut w = LogWriter::with_options(&a.out, &meta, opts)?;
    let threads = rayon::current_num_threads().max(1);
    let maker = SampleMaker {
        a: &a,
        volumes: &volumes,
        geom,
        slicer: Slicer::new(geom),
        pool: (0..threads).map(|_| Mutex::new(renderer.clone())).collect(),
        how: ViewDraw {
            views: a.views,
            max_angle_rad: max_angle_deg.to_radians(),
            shift_mm: a.shift_mm,
            small,
        },
        threshold_px,
        special_case: rcfg.special_case,
        heart,
    };
    let pb = util::progress(a.count as u64, "simulate");
    let mut tally = Tally::default();
    for start in (0..a.count).step_by(4 * threads) {
        let end = (start + 4 * threads).min(a.count);
        let samples: Vec<Sample> = (start..end)
            .into_par_iter()
            .map(|k| maker.make(k))
            .collect::<Result<_>>()?;
        for s in samples {
            write_sample(&mut w, &geom, &s)?;
            tally.add(&s);
        }
        pb.set_position(tally.written as u64);
        if util::interrupted() {
            tally.interrupted = true;
            break;
        }
    }
    pb.finish_and_clear();
    let summary = w.finish()?;
    report(&a, &volumes, &geom, &tally, &summary, t0.elapsed().as_secs_f64())
}

/// Print what was written and write `--json`; an interrupt is reported as an error.
fn report(
    a: &Args,
    volumes: &[SimVolume],
    geom: &SectorGeometry,
    t: &Tally,
    summary: &logs::WriteSummary,
    secs: f64,
) -> Result<()> {
    let size = std::fs::metadata(&a.out).map(|m| m.len()).unwrap_or(0);
    println!(
        "simulate: {} {} views of {} volumes at {}x{} -> {} ({:.1} MB, {} messages, {} chunks) in {secs:.1} s",
        t.written,
        a.views.kind(),
        volumes.len(),
        geom.width,
        geom.height,
        a.out.display(),
        size as f64 / 1e6,
        summary.messages,
        summary.chunks
    );
    println!(
        "simulate: all of LV/RV/LA/RA visible in {}, artifacts in {}{}",
        t.visible_all,
        t.with_artifacts,
        if a.views == Views::Random {
            format!(
                ", {:.1} draws per random view",
                t.tries as f64 / t.written.max(1) as f64
            )
        } else {
            String::new()
        }
    );
    if let Some(j) = &a.json {
        let s = SimulateJson {
            all_c_in_visible: t.visible_all,
            bytes: size,
            chunks: summary.chunks,
            draws_per_view: t.tries as f64 / t.written.max(1) as f64,
            interrupted: t.interrupted,
            messages: summary.messages,
            out: &a.out,
            samples: t.written,
            seconds: secs,
            views: a.views,
            volumes: volumes.iter().map(|v| v.name.as_str()).collect(),
            with_artifacts: t.with_artifacts,
        };
        util::write_json(j, &s)?;
    }
    if t.interrupted {
        bail!(
            "interrupted after {} of {} samples ({} is finished and readable)",
            t.written,
            a.count,
            a.out.display()
        );
    }
    Ok(())
}

/// The `--json` summary of `simulate`.
#[derive(serde::Serialize)]
struct SimulateJson<'a> {
    /// Views with every entity of `c_in` (LV, RV, LA, RA) visible.
    all_c_in_visible: usize,
    /// Size of the dataset MCAP (bytes).
    bytes: u64,
    /// MCAP chunks written.
    chunks: u64,
    /// Pose draws per view written (the `--small-chamber-px` filter and redraws raise it above 1).
    draws_per_view: f64,
    /// Whether Ctrl-C cut the run short.
    interrupted: bool,
    /// MCAP messages written.
    messages: u64,
    /// The dataset MCAP.
    out: &'a Path,
    /// Views written.
    samples: usize,
    /// Wall time of the run (s).
    seconds: f64,
    /// Which views were drawn (`--views`).
    views: Views,
    /// Names of the volumes the views were cut from.
    volumes: Vec<&'a str>,
    /// Views rendered with at least one special-case artifact.
    with_artifacts: usize,
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn perturbation_stays_within_the_angle() {
        let r = ProbePose::new(nalgebra::Isometry3::identity());
        let mut rng = util::rng(1, 2);
        for _ in 0..200 {
            let p = perturbed_pose(&r, 3f64.to_radians(), &mut rng);
            assert!(p.angle_to(&r) <= 3f64.to_radians() + 1e-12);
            assert_eq!(p.origin(), r.origin());
        }
        let q = random_rotation(&mut rng);
        assert!((q.norm() - 1.0).abs() < 1e-12);
    }
    #[test]
    fn shift_moves_the_origin_in_the_skin_plane_only() {
        let r = ProbePose::new(nalgebra::Isometry3::rotation(nalgebra::Vector3::new(0.3, -0.2, 0.1)));
        let mut rng = util::rng(3, 4);
        let mut farthest: f64 = 0.0;
        for _ in 0..500 {
            let p = shifted_pose(&r, &r, 10.0, &mut rng);
            let d = p.origin() - r.origin();
            assert!(d.norm() <= 10.0 + 1e-9);
            assert!(d.dot(&r.axis(2)).abs() < 1e-9, "no move along the beam axis");
            assert_eq!(p.world_from_probe.rotation, r.world_from_probe.rotation);
            farthest = farthest.max(d.norm());
        }
        assert!(farthest > 9.0, "the disc is covered: {farthest}");
    }
    #[test]
    fn class_map_keeps_entities_only() {
        let mut m = vec![0, 1, 7, 8, 9, 20, 25, 4];
        to_class_map(&mut m);
        assert_eq!(m, vec![0, 1, 7, 0, 0, 0, 0, 4]);
        assert_eq!(visible_in(&[2u8; 50], 40.0), vec!["LV"]);
    }
}
