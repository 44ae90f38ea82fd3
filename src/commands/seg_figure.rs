//! `usview seg-figure`: ground truth beside several segmenters on the same frames (the paper's
//! segmentation comparison figure, `fig: experiment_1`).
use crate::logs::DatasetSource;
use crate::seg::{Precision, Segmenter};
use crate::util::imaging::{overlay_class_map, save_png};
use anyhow::{bail, Context, Result};
use image::RgbImage;
use std::path::PathBuf;

/// Draw a grid: one row per chosen frame (B-mode, ground truth, then each model's class map over
/// the frame), one column per model, with the frame's artifacts as the row label.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Dataset MCAP (frames with `/us/labels`), e.g. the special-case set.
    #[arg(long)]
    pub data: PathBuf,
    /// Segmenter weights, one column each (repeat the flag), in order.
    #[arg(long = "weights", required = true)]
    pub weights: Vec<PathBuf>,
    /// Column titles for the models (default: the weights' file stems), same order.
    #[arg(long = "name")]
    pub names: Vec<String>,
    /// Frame indices (0-based, in file order), e.g. `3,17,40`; default: the first frame of
    /// each artifact (lung shadow, low contrast, dropout, clutter, gain) in turn, `--rows` in all.
    #[arg(long, value_delimiter = ',')]
    pub frames: Vec<usize>,
    /// Rows when `--frames` is not given.
    #[arg(long, default_value_t = 4)]
    pub rows: usize,
    #[command(flatten)]
    pub threads: super::args::Threads,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
}

const TITLE_H: u32 = 26;

pub fn run(a: Args) -> Result<()> {
    {
        let mut inputs = vec![a.data.clone()];
        for w in &a.weights {
            inputs.extend(crate::util::with_sidecars(w));
        }
        crate::util::check_outputs(&[("--out", Some(a.out.as_path()))], &inputs)?;
    }
    if !a.names.is_empty() && a.names.len() != a.weights.len() {
        bail!("--name given {} times for {} --weights", a.names.len(), a.weights.len());
    }
    if a.rows == 0 {
        bail!("--rows must be >= 1");
    }
    a.threads.apply()?;
    // the readers' errors name the file
    let frames: Vec<_> = DatasetSource::open(&a.data)?.collect::<Result<_, _>>()?;
    if frames.is_empty() {
        bail!("{}: no frames", a.data.display());
    }
    let chosen = choose_frames(&a, &frames)?;
    let models: Vec<Segmenter> = a
        .weights
        .iter()
        .map(|w| Segmenter::load_with(w, tch::Device::Cpu, Precision::Exact))
        .collect::<Result<_, _>>()?;
    let names: Vec<String> = if a.names.is_empty() {
        a.weights
            .iter()
            .map(|w| {
                w.file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default()
            })
            .collect()
    } else {
        a.names.clone()
    };
    let mut rows: Vec<Vec<RgbImage>> = Vec::new();
    for &i in &chosen {
        let f = &frames[i];
        let (w, h) = (f.width, f.height);
        let labels = f
            .labels
            .as_ref()
            .with_context(|| format!("frame {i} of {} has no /us/labels", a.data.display()))?;
        let mut row = vec![
            overlay_class_map(&f.image, &vec![0; w * h], w, h),
            overlay_class_map(&f.image, labels, w, h),
        ];
        for m in &models {
            let s = m.predict(&f.image, w, h)?;
            row.push(overlay_class_map(&f.image, &s.class_map, w, h));
        }
        rows.push(row);
    }
    let img = compose(&rows, names, &chosen, &frames)?;
    save_png(&img, &a.out)?;
    println!(
        "seg-figure: {} frames x {} models -> {}",
        chosen.len(),
        models.len(),
        a.out.display()
    );
    Ok(())
}

/// The frames to show: `--frames`, or one frame per artifact kind in turn, then the first
/// others, up to `--rows`.
fn choose_frames(a: &Args, frames: &[crate::logs::DatasetFrame]) -> Result<Vec<usize>> {
    let tags = crate::logs::DatasetFrame::artifact_tags;
    Ok(if a.frames.is_empty() {
        let mut out = Vec::new();
        for tag in crate::sim::render::ARTIFACT_TAGS.iter().cycle().take(5 * a.rows) {
            if out.len() == a.rows {
                break;
            }
            if let Some(i) = (0..frames.len()).find(|&i| !out.contains(&i) && tags(&frames[i]).contains(tag)) {
                out.push(i);
            }
        }
        for i in 0..frames.len() {
            if out.len() == a.rows {
                break;
            }
            if !out.contains(&i) {
                out.push(i);
            }
        }
        out
    } else {
        if let Some(&i) = a.frames.iter().find(|&&i| i >= frames.len()) {
            bail!("--frames {i}: {} has {} frames", a.data.display(), frames.len());
        }
        a.frames.clone()
    })
}

/// The figure: a title row (B-mode, ground truth, one column per model), then one row per
/// chosen frame labelled with its index and artifacts.
fn compose(
    rows: &[Vec<RgbImage>],
    names: Vec<String>,
    chosen: &[usize],
    frames: &[crate::logs::DatasetFrame],
) -> Result<RgbImage> {
    let tags = crate::logs::DatasetFrame::artifact_tags;
    let (cw, ch) = (rows[0][0].width(), rows[0][0].height());
    let mut titles = vec!["B-mode".to_string(), "ground truth".to_string()];
    titles.extend(names);
    let label_w = 190u32;
    let gap = 4u32;
    let cols = titles.len() as u32;
    let width = label_w + cols * (cw + gap);
    let height = TITLE_H + rows.len() as u32 * (ch + gap);
    let mut img = RgbImage::from_pixel(width, height, image::Rgb([255, 255, 255]));
    for (c, t) in titles.iter().enumerate() {
        let strip = crate::acquire::report::text_strip(t, cw, TITLE_H, 15)?;
        image::imageops::replace(&mut img, &strip, (label_w + c as u32 * (cw + gap)) as i64, 0);
    }
    for (r, (row, &i)) in rows.iter().zip(chosen).enumerate() {
        let y = TITLE_H + r as u32 * (ch + gap);
        let t = tags(&frames[i]);
        let short: Vec<&str> = t
            .iter()
            .map(|&x| match x {
                "lung_shadow" => "lung",
                "low_contrast" => "contrast",
                other => other,
            })
            .collect();
        let label = format!(
            "#{i} {}",
            if short.is_empty() {
                "clean".into()
            } else {
                short.join("+")
            }
        );
        let strip = crate::acquire::report::text_strip(&label, label_w, 24, 12)?;
        image::imageops::replace(&mut img, &strip, 0, (y + ch / 2 - 12) as i64);
        for (c, panel) in row.iter().enumerate() {
            image::imageops::replace(&mut img, panel, (label_w + c as u32 * (cw + gap)) as i64, y as i64);
        }
    }
    Ok(img)
}
