//! `usview merge-data`: several dataset MCAPs (`simulate` files, `acquire` run logs) into one
//! training dataset; every frame keeps its ground truth and says where it came from.
use crate::anatomy::NUM_CLASSES;
use crate::logs::polygon::{self, PolygonOptions};
use crate::logs::{
    self, topics, DatasetReader, LogWriter, SampleRecord, Stamp, UsviewMetadata, ViewKind, WriterOptions,
};
use crate::sim::ProbePose;
use crate::util;
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// Merge dataset MCAPs into one: the frames of every `--data` file in turn, renumbered, each with
/// its image, ground-truth class map, outlines, pose and `/dataset/sample` record. The record's
/// `source` names the input file and the frame's index there (and, for a run log of `acquire`,
/// the episode, step and perception that chose the actions), so a training set built from
/// simulated views and from the frames a closed loop visited can be traced back frame by frame.
///
/// A run log repeats its view on every hold (the probe does not move): those repeats are dropped
/// unless `--keep-repeats`. `--every K` keeps frames 0, K, 2K, ... of each input (one value for
/// all inputs, or one per `--data`).
#[derive(clap::Args, Debug, serde::Serialize)]
pub struct Args {
    /// Input dataset MCAP (repeatable): a `usview simulate` file, an `acquire` run log (a run is a
    /// dataset) or an earlier `merge-data` output. Every frame needs its `/us/labels`.
    #[arg(long = "data", required = true)]
    pub data: Vec<PathBuf>,
    /// Keep one frame in K of each input: one value for every input, or one per `--data` in order.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub every: Vec<usize>,
    /// Keep the repeated views of a run log's holds (same episode, same pose as the frame before).
    #[arg(long)]
    pub keep_repeats: bool,
    /// Output MCAP.
    #[arg(long)]
    pub out: PathBuf,
    /// Close a chunk (survives a crash) every this many messages.
    #[arg(long, default_value_t = 64)]
    pub flush_every: usize,
    /// Write a JSON summary (frames read and kept per input) here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// What one input contributed.
#[derive(Debug, Clone, serde::Serialize)]
pub struct InputSummary {
    pub file: String,
    /// The command that wrote the input (`simulate`, `acquire`, `merge-data`).
    pub command: String,
    pub every: usize,
    pub frames_read: u64,
    pub repeats_dropped: u64,
    pub frames_kept: u64,
    /// Set when the input was cut short or damaged (the intact frames before it are kept).
    pub truncated: Option<String>,
}

/// The per-input strides of `--every`.
fn strides(every: &[usize], inputs: usize) -> Result<Vec<usize>> {
    let v = match every.len() {
        1 => vec![every[0]; inputs],
        n if n == inputs => every.to_vec(),
        n => bail!("--every: give one value or one per --data ({inputs}), got {n}"),
    };
    if v.contains(&0) {
        bail!("--every must be >= 1");
    }
    Ok(v)
}

/// The file name used in the provenance (the input's name without its folder).
fn file_label(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| p.display().to_string())
}

/// The record of a merged frame: the input's record (or a minimal one), renumbered, its source
/// completed with the input file and index.
fn merged_record(frame: &logs::DatasetFrame, command: &str, file: &str, index: u32) -> SampleRecord {
    let mut rec = frame.sample.clone().unwrap_or_else(|| SampleRecord {
        index: frame.index,
        phantom_seed: frame.phantom_seed,
        volume: String::new(),
        view: frame.view.unwrap_or(ViewKind::Random),
        pose_mm_xyzw: frame.pose.unwrap_or([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
        angle_from_reference_deg: 0.0,
        plane_angle_from_reference_deg: 0.0,
        in_plane_angle_from_reference_deg: 0.0,
        render_seed: 0,
        special_case: false,
        artifacts: frame.artifacts.clone(),
        visible: Vec::new(),
        source: None,
        cardiac_phase: None,
    });
    let mut src = rec.source.take().unwrap_or_default();
    if src.command.is_none() {
        src.command = Some(command.to_string());
    }
    // an earlier merge's provenance is kept: it already names the original file
    if src.file.is_none() {
        src.file = Some(file.to_string());
        src.file_index = Some(frame.index);
    }
    rec.source = Some(src);
    rec.index = index;
    rec
}

/// Same episode and same pose as the frame before: a hold's repeated view.
fn is_repeat(prev: Option<&SampleRecord>, rec: &SampleRecord) -> bool {
    let Some(p) = prev else { return false };
    let episode = |r: &SampleRecord| r.source.as_ref().and_then(|s| s.episode);
    rec.view == ViewKind::Acquired
        && episode(p).is_some()
        && episode(p) == episode(rec)
        && p.pose_mm_xyzw == rec.pose_mm_xyzw
}

/// One input merged: what it contributed, and whether an interrupt stopped it.
struct Merged {
    summary: InputSummary,
    interrupted: bool,
}

/// Append the frames of `reader` (one in `every`, hold repeats dropped unless `keep_repeats`) to
/// `w`, numbering them from `*next` on.
fn merge_input(
    w: &mut LogWriter,
    reader: &mut DatasetReader,
    every: usize,
    keep_repeats: bool,
    next: &mut u32,
) -> Result<Merged> {
    let geom = *reader.geometry();
    let command = reader.metadata().command.clone();
    let file = file_label(Path::new(reader.path()));
    let mut s = InputSummary {
        file: reader.path().to_string(),
        command: command.clone(),
        every,
        frames_read: 0,
        repeats_dropped: 0,
        frames_kept: 0,
        truncated: None,
    };
    let mut prev: Option<SampleRecord> = None;
    let mut position = 0u64;
    for frame in reader.by_ref() {
        let frame = frame?;
        s.frames_read += 1;
        let Some(labels) = &frame.labels else {
            bail!(
                "{}: frame {} has no /us/labels (ground truth); merge-data needs labelled frames",
                s.file,
                frame.index
            );
        };
        let rec = merged_record(&frame, &command, &file, *next);
        if !keep_repeats && is_repeat(prev.as_ref(), &rec) {
            s.repeats_dropped += 1;
            continue;
        }
        prev = Some(rec.clone());
        position += 1;
        if !(position - 1).is_multiple_of(every as u64) {
            continue;
        }
        let st = Stamp::periodic(*next, 100_000_000);
        w.write_mono8(topics::US_IMAGE, st, geom.width, geom.height, &frame.image)?;
        w.write_mono8(topics::US_LABELS, st, geom.width, geom.height, labels)?;
        w.write_proto(
            topics::US_LABELS_RGB,
            st,
            &logs::label_rgb_image(st.log_time_ns, geom.width as u32, geom.height as u32, labels),
        )?;
        let outlines =
            polygon::class_polygons(labels, geom.width, geom.height, NUM_CLASSES, &PolygonOptions::default());
        w.write_proto(
            topics::US_ANNOTATIONS,
            st,
            &logs::mask_outlines(st.log_time_ns, &outlines),
        )?;
        if let Some(p) = frame.pose {
            w.write_pose(st, &ProbePose::from_array(p))?;
        }
        w.write_sample(st, &rec)?;
        *next = next.checked_add(1).context("more than 2^32 frames")?;
        s.frames_kept += 1;
        if util::interrupted() {
            return Ok(Merged {
                summary: s,
                interrupted: true,
            });
        }
    }
    s.truncated = reader.truncation().map(|t| t.cause);
    Ok(Merged {
        summary: s,
        interrupted: false,
    })
}

pub fn run(a: Args) -> Result<()> {
    let every = strides(&a.every, a.data.len())?;
    util::check_outputs(
        &[("--out", Some(a.out.as_path())), ("--json", a.json.as_deref())],
        &a.data,
    )?;
    let mut readers = Vec::with_capacity(a.data.len());
    for p in &a.data {
        readers.push(DatasetReader::open(p)?);
    }
    let geom = *readers[0].geometry();
    for r in &readers[1..] {
        if *r.geometry() != geom {
            bail!(
                "{}: image geometry {}x{} differs from {} ({}x{}); merge datasets of one image size",
                r.path(),
                r.geometry().width,
                r.geometry().height,
                readers[0].path(),
                geom.width,
                geom.height
            );
        }
    }
    let inputs: Vec<serde_json::Value> = readers
        .iter()
        .map(|r| serde_json::json!({"file": r.path(), "command": r.metadata().command, "config": r.metadata().config}))
        .collect();
    let meta = UsviewMetadata::new("merge-data", geom, serde_json::json!({"args": &a, "inputs": inputs}));
    let opts = WriterOptions {
        flush_every_messages: a.flush_every.max(1),
        ..Default::default()
    };
    let mut w = LogWriter::with_options(&a.out, &meta, opts)?;
    util::install_ctrlc();
    let (mut next, mut interrupted) = (0u32, false);
    let mut summaries = Vec::new();
    let pb = util::progress(readers.len() as u64, "merge-data");
    for (reader, k) in readers.iter_mut().zip(&every) {
        let s = merge_input(&mut w, reader, *k, a.keep_repeats, &mut next)?;
        interrupted = s.interrupted;
        summaries.push(s.summary);
        pb.inc(1);
        if interrupted {
            break;
        }
    }
    pb.finish_and_clear();
    let written = w.finish()?;
    for s in &summaries {
        println!(
            "merge-data: {} ({}): {} frames read, {} kept (every {}), {} hold repeats dropped{}",
            s.file,
            s.command,
            s.frames_read,
            s.frames_kept,
            s.every,
            s.repeats_dropped,
            s.truncated
                .as_ref()
                .map(|c| format!(", cut short: {c}"))
                .unwrap_or_default()
        );
    }
    println!(
        "merge-data: {next} frames -> {} ({} messages, {} chunks)",
        a.out.display(),
        written.messages,
        written.chunks
    );
    if let Some(j) = &a.json {
        let v = MergeJson {
            frames: next,
            inputs: &summaries,
            interrupted,
            out: &a.out,
        };
        util::write_json(j, &v)?;
    }
    if interrupted {
        bail!(
            "interrupted after {next} frames ({} is finished and readable)",
            a.out.display()
        );
    }
    Ok(())
}

/// The `--json` summary of `merge-data`.
#[derive(serde::Serialize)]
struct MergeJson<'a> {
    /// Frames written to the merged dataset.
    frames: u32,
    /// What each input contributed, in `--data` order.
    inputs: &'a [InputSummary],
    /// Whether Ctrl-C cut the merge short (the output holds the frames before it).
    interrupted: bool,
    /// The merged dataset MCAP.
    out: &'a Path,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strides_take_one_or_one_per_input() {
        assert_eq!(strides(&[3], 2).unwrap(), vec![3, 3]);
        assert_eq!(strides(&[1, 4], 2).unwrap(), vec![1, 4]);
        assert!(strides(&[1, 2, 3], 2).is_err());
        assert!(strides(&[0], 1).is_err());
    }
}
