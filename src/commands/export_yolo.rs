//! `usview export-yolo`: an MCAP dataset (image + `/us/labels` class map per frame) as an
//! Ultralytics YOLO-seg folder with polygon labels.
use crate::logs::polygon::PolygonOptions;
use crate::logs::yolo::YoloWriter;
use crate::logs::DatasetReader;
use crate::util;
use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Export a dataset MCAP as an Ultralytics YOLO-seg folder: `data.yaml` (path, train, val,
/// names 0: RV ... 6: AO), `images/<split>/<stem>_<frame>.png`, `labels/<split>/<stem>_<frame>.txt`
/// with one normalised polygon row per connected region of each class.
///
/// Without `--split`, every k-th frame goes to `val` so that a fraction `--val-fraction` does
/// (frames 0, 1/f, 2/f, ...). Several files may be exported into one folder (one per split, or
/// several into the same split): names carry the file stem, and data.yaml lists every split present.
#[derive(clap::Args, Debug, serde::Serialize)]
pub struct Args {
    /// Dataset MCAP written by `usview simulate` (or any usview file with /us/image + /us/labels).
    #[arg(long)]
    pub data: PathBuf,
    /// Output folder (created; existing files of other splits are kept).
    #[arg(long)]
    pub out: PathBuf,
    /// Fraction of the frames exported to `val` (the rest to `train`).
    #[arg(long, default_value_t = 0.1, conflicts_with = "split")]
    pub val_fraction: f64,
    /// Put every frame in this split instead.
    #[arg(long, value_parser = ["train", "val", "test"])]
    pub split: Option<String>,
    /// Douglas-Peucker tolerance of the polygons (pixels).
    #[arg(long, default_value_t = 0.75)]
    pub tolerance_px: f64,
    /// Regions smaller than this many pixels are not exported.
    #[arg(long, default_value_t = 8)]
    pub min_area_px: usize,
    /// Write a JSON summary here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Whether the `k`-th frame (0-based, in file order) goes to `val` for a fraction `f`: frames
/// where `floor(k f)` steps up, starting with frame 0, so `ceil(n f)` of the first `n` do.
pub fn is_val_frame(k: u64, f: f64) -> bool {
    if f <= 0.0 {
        return false;
    }
    k == 0 || (k as f64 * f).floor() > ((k - 1) as f64 * f).floor()
}

pub fn run(a: Args) -> Result<()> {
    crate::util::check_outputs(&[("--json", a.json.as_deref())], std::slice::from_ref(&a.data))?;
    if !(0.0..=1.0).contains(&a.val_fraction) {
        bail!("--val-fraction must be in [0, 1], got {}", a.val_fraction);
    }
    if !(a.tolerance_px.is_finite() && a.tolerance_px >= 0.0) {
        bail!("--tolerance-px must be >= 0, got {}", a.tolerance_px);
    }
    if a.data.extension().is_some_and(|e| e == "yaml" || e == "yml") {
        bail!(
            "{} is already a YOLO dataset; export-yolo reads a usview .mcap",
            a.data.display()
        );
    }
    util::install_ctrlc();
    let reader = DatasetReader::open(&a.data)?;
    let g = *reader.geometry();
    let stem: String = a
        .data
        .file_stem()
        .map(|s| {
            s.to_string_lossy()
                .chars()
                .map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' })
                .collect()
        })
        .unwrap_or_else(|| "frame".into());
    let opts = PolygonOptions {
        tolerance_px: a.tolerance_px,
        min_area_px: a.min_area_px,
    };
    let mut yw = YoloWriter::new(&a.out, opts)?;
    let (_, file_len) = reader.progress_bytes();
    let pb = util::progress(file_len, "export-yolo");
    let (mut k, mut unlabelled, mut empty) = (0u64, 0u64, 0u64);
    let mut reader = reader;
    let mut interrupted = false;
    while let Some(frame) = reader.next() {
        let f = frame?;
        pb.set_position(reader.progress_bytes().0);
        let Some(labels) = &f.labels else {
            unlabelled += 1;
            continue;
        };
        let split = match &a.split {
            Some(s) => s.as_str(),
            None if is_val_frame(k, a.val_fraction) => "val",
            None => "train",
        };
        let n = yw
            .add(
                split,
                &format!("{stem}_{:06}", f.index),
                g.width,
                g.height,
                &f.image,
                labels,
            )
            .with_context(|| format!("frame {}", f.index))?;
        if n == 0 {
            empty += 1;
        }
        k += 1;
        if util::interrupted() {
            interrupted = true;
            break;
        }
    }
    pb.finish_and_clear();
    if k == 0 {
        bail!("{}: no frame with /us/image and /us/labels to export", a.data.display());
    }
    let yaml = yw.finish()?;
    let counts: Vec<String> = yw.counts().iter().map(|(s, n)| format!("{n} {s}")).collect();
    println!(
        "export-yolo: {k} frames ({}) with {} polygons, {empty} background-only -> {}",
        counts.join(", "),
        yw.polygons_written(),
        yaml.display()
    );
    if unlabelled > 0 {
        println!("export-yolo: skipped {unlabelled} frames without /us/labels");
    }
    if let Some(t) = reader.truncation() {
        println!(
            "export-yolo: input was cut short or damaged ({}): exported the {} whole frames of its intact chunks",
            t.cause, t.frames_recovered
        );
    }
    if let Some(j) = &a.json {
        let summary = ExportJson {
            args: &a,
            background_only: empty,
            data: &a.data,
            data_yaml: &yaml,
            frames: k,
            out: &a.out,
            polygons: yw.polygons_written(),
            skipped_unlabelled: unlabelled,
            splits: yw.counts(),
            truncated: reader.truncation().map(|t| t.cause),
        };
        util::write_json(j, &summary)?;
    }
    if interrupted {
        bail!("interrupted after {k} frames (data.yaml written)");
    }
    Ok(())
}

/// The `--json` summary of `export-yolo`.
#[derive(serde::Serialize)]
struct ExportJson<'a> {
    /// The command's arguments.
    args: &'a Args,
    /// Frames exported with an empty label file (no instance in them).
    background_only: u64,
    /// The dataset MCAP read.
    data: &'a Path,
    /// The `data.yaml` written.
    data_yaml: &'a Path,
    /// Frames exported.
    frames: u64,
    /// The output folder.
    out: &'a Path,
    /// Polygons written over all label files.
    polygons: usize,
    /// Frames skipped for having no `/us/labels` image.
    skipped_unlabelled: u64,
    /// Images per split (`train`, `val`).
    splits: &'a BTreeMap<String, usize>,
    /// Why the input was cut short or damaged; `null` when it was whole.
    truncated: Option<String>,
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn val_frames_are_evenly_spaced() {
        let n = (0..100).filter(|&k| is_val_frame(k, 0.1)).count();
        assert_eq!(n, 10);
        assert!(is_val_frame(0, 0.1) && is_val_frame(10, 0.1) && !is_val_frame(5, 0.1));
        assert_eq!((0..5).filter(|&k| is_val_frame(k, 0.1)).count(), 1);
        assert_eq!((0..7).filter(|&k| is_val_frame(k, 0.0)).count(), 0);
        assert_eq!((0..7).filter(|&k| is_val_frame(k, 1.0)).count(), 7);
    }
}
