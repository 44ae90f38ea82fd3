//! Ultralytics YOLO-seg interchange: write a dataset folder (`data.yaml`, `images/<split>/*.png`,
//! `labels/<split>/*.txt` with normalised polygons) and read one back into class maps.
//!
//! A label row is `<class> x1 y1 ... xn yn` with coordinates normalised by the image width and
//! height (pixel-corner origin, see [`super::polygon`]); an empty or missing label file is a
//! background image. A 5-value row (`<class> cx cy w h`, a detection box) reads as its rectangle.

use super::polygon::{self, Polygon, PolygonOptions};
use super::LogError;
use crate::anatomy::{Entity, NUM_CLASSES};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The splits a dataset folder may hold.
pub(crate) const SPLITS: [&str; 3] = ["train", "val", "test"];

fn yerr(msg: String) -> LogError {
    LogError::Yolo(msg)
}

/// A YOLO file error keeping its cause; `path` names the file (and what was wrong with it).
fn yfile<E: Into<Box<dyn std::error::Error + Send + Sync>>>(
    path: impl std::fmt::Display,
) -> impl FnOnce(E) -> LogError {
    let path = path.to_string();
    move |e| LogError::YoloFile { path, source: e.into() }
}

/// `data.yaml` as written by [`YoloWriter`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct DataYaml {
    pub path: String,
    pub train: Option<String>,
    pub val: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub test: Option<String>,
    pub nc: usize,
    pub names: BTreeMap<usize, String>,
}

/// Writes images and polygon labels into a YOLO-seg folder.
pub struct YoloWriter {
    root: PathBuf,
    opts: PolygonOptions,
    counts: BTreeMap<String, usize>,
    polygons: usize,
}

impl YoloWriter {
    /// Write into `root` (created when missing; existing files of other splits are kept).
    pub fn new(root: impl AsRef<Path>, opts: PolygonOptions) -> Result<Self, LogError> {
        let root = root.as_ref().to_path_buf();
        std::fs::create_dir_all(&root).map_err(|err| LogError::Io {
            path: root.display().to_string(),
            err,
        })?;
        Ok(Self {
            root,
            opts,
            counts: BTreeMap::new(),
            polygons: 0,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Images written per split.
    pub fn counts(&self) -> &BTreeMap<String, usize> {
        &self.counts
    }

    /// Polygons written in all.
    pub fn polygons_written(&self) -> usize {
        self.polygons
    }

    /// Write one sample: `image` (mono8) as `images/<split>/<name>.png` and the polygons of
    /// `class_map` (0 background, 1 + class id) as `labels/<split>/<name>.txt`. Returns the
    /// number of polygons.
    pub fn add(
        &mut self,
        split: &str,
        name: &str,
        w: usize,
        h: usize,
        image: &[u8],
        class_map: &[u8],
    ) -> Result<usize, LogError> {
        if !SPLITS.contains(&split) {
            return Err(yerr(format!("unknown split {split:?} (train, val or test)")));
        }
        if image.len() != w * h || class_map.len() != w * h {
            return Err(yerr(format!(
                "{name}: image {} / labels {} bytes for {w}x{h}",
                image.len(),
                class_map.len()
            )));
        }
        let img_dir = self.root.join("images").join(split);
        let lbl_dir = self.root.join("labels").join(split);
        for d in [&img_dir, &lbl_dir] {
            std::fs::create_dir_all(d).map_err(|err| LogError::Io {
                path: d.display().to_string(),
                err,
            })?;
        }
        let img_path = img_dir.join(format!("{name}.png"));
        let (wu, hu) = (u32::try_from(w), u32::try_from(h));
        let (Ok(wu), Ok(hu)) = (wu, hu) else {
            return Err(yerr(format!("{name}: image {w}x{h} too large")));
        };
        let gray = image::GrayImage::from_raw(wu, hu, image.to_vec())
            .ok_or_else(|| yerr(format!("{name}: image buffer does not match {w}x{h}")))?;
        gray.save(&img_path).map_err(yfile(img_path.display()))?;
        let polys = polygon::class_polygons(class_map, w, h, NUM_CLASSES, &self.opts);
        let text = label_text(&polys, w, h);
        let lbl_path = lbl_dir.join(format!("{name}.txt"));
        std::fs::write(&lbl_path, text).map_err(|err| LogError::Io {
            path: lbl_path.display().to_string(),
            err,
        })?;
        *self.counts.entry(split.to_string()).or_default() += 1;
        self.polygons += polys.len();
        Ok(polys.len())
    }

    /// Write `data.yaml` listing every split folder present under the root; returns its path.
    pub fn finish(&self) -> Result<PathBuf, LogError> {
        let abs = std::path::absolute(&self.root).unwrap_or_else(|_| self.root.clone());
        let has = |s: &str| self.root.join("images").join(s).is_dir();
        let split = |s: &str| has(s).then(|| format!("images/{s}"));
        let yaml = DataYaml {
            path: abs.display().to_string(),
            train: split("train"),
            val: split("val"),
            test: split("test"),
            nc: NUM_CLASSES,
            names: Entity::ALL
                .iter()
                .map(|e| (e.class_id(), e.name().to_string()))
                .collect(),
        };
        let body = serde_yaml_ng::to_string(&yaml).map_err(yfile("data.yaml"))?;
        let text = format!(
            "# Ultralytics YOLO-seg dataset written by usview {}\n{body}",
            env!("CARGO_PKG_VERSION")
        );
        let p = self.root.join("data.yaml");
        crate::util::write_atomic(&p, text.as_bytes()).map_err(|e| LogError::YoloFile {
            path: p.display().to_string(),
            source: e.into(),
        })?;
        Ok(p)
    }
}

/// Label file text for `(class id, polygon in pixels)`: one row per polygon, normalised.
pub(crate) fn label_text(polys: &[(usize, Polygon)], w: usize, h: usize) -> String {
    let mut s = String::new();
    for (class, poly) in polys {
        let _ = write!(s, "{class}");
        for &(x, y) in poly {
            let _ = write!(
                s,
                " {:.6} {:.6}",
                (x / w as f64).clamp(0.0, 1.0),
                (y / h as f64).clamp(0.0, 1.0)
            );
        }
        s.push('\n');
    }
    s
}

/// Parse a label file's text into `(class id, polygon in pixels)` for a `w x h` image.
pub(crate) fn parse_label_text(text: &str, w: usize, h: usize, what: &str) -> Result<Vec<(usize, Polygon)>, LogError> {
    let mut out = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let bad = |m: &str| yerr(format!("{what}:{}: {m}", ln + 1));
        let mut it = line.split_whitespace();
        let class: usize = it
            .next()
            .and_then(|t| t.parse().ok())
            .ok_or_else(|| bad("class is not an integer"))?;
        let vals = it
            .map(|t| t.parse::<f64>().ok().filter(|v| v.is_finite()))
            .collect::<Option<Vec<f64>>>();
        let vals = vals.ok_or_else(|| bad("coordinate is not a number"))?;
        if let Some(v) = vals.iter().find(|v| !(-1e-6..=1.0 + 1e-6).contains(*v)) {
            return Err(bad(&format!(
                "coordinate {v} is outside [0, 1]: YOLO labels are normalised by the image size"
            )));
        }
        let (wf, hf) = (w as f64, h as f64);
        let poly: Polygon = if vals.len() == 4 {
            let (cx, cy, bw, bh) = (vals[0] * wf, vals[1] * hf, vals[2] * wf / 2.0, vals[3] * hf / 2.0);
            vec![
                (cx - bw, cy - bh),
                (cx + bw, cy - bh),
                (cx + bw, cy + bh),
                (cx - bw, cy + bh),
            ]
        } else if vals.len() >= 6 && vals.len() % 2 == 0 {
            vals.chunks_exact(2).map(|p| (p[0] * wf, p[1] * hf)).collect()
        } else {
            return Err(bad(&format!(
                "{} coordinates: need an even number >= 6 (or a 4-value box)",
                vals.len()
            )));
        };
        out.push((class, poly));
    }
    Ok(out)
}

/// One image of a YOLO dataset: its files.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct YoloItem {
    pub split: String,
    pub image: PathBuf,
    pub label: PathBuf,
}

/// One loaded sample: the image as mono8, the polygons (pixels) and their rasterised class map
/// (0 background, 1 + class id; later polygons overwrite earlier ones).
#[derive(Debug, Clone, PartialEq)]
pub struct YoloSample {
    pub split: String,
    pub image_path: PathBuf,
    pub width: usize,
    pub height: usize,
    pub image: Vec<u8>,
    pub polygons: Vec<(usize, Polygon)>,
    pub class_map: Vec<u8>,
}

/// A YOLO-seg dataset described by a `data.yaml`.
#[derive(Debug, Clone)]
pub struct YoloDataset {
    pub root: PathBuf,
    /// Class names by id.
    pub names: Vec<String>,
    pub items: Vec<YoloItem>,
}

fn is_image(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| ["png", "jpg", "jpeg", "bmp"].contains(&e.to_ascii_lowercase().as_str()))
}

/// Ultralytics' label path of an image: the last `images` path component becomes `labels`,
/// the extension `.txt`.
pub(crate) fn label_path_for(image: &Path) -> PathBuf {
    let comps: Vec<_> = image.components().collect();
    let pos = comps.iter().rposition(|c| c.as_os_str() == "images");
    let mut p = PathBuf::new();
    for (i, c) in comps.iter().enumerate() {
        if Some(i) == pos {
            p.push("labels");
        } else {
            p.push(c.as_os_str());
        }
    }
    p.with_extension("txt")
}

impl YoloDataset {
    /// Read `data.yaml` and list its images (splits `train`, `val`, `test`; each a folder, a
    /// list of folders, or a `.txt` file listing images, relative to `path`).
    pub fn open(yaml: impl AsRef<Path>) -> Result<Self, LogError> {
        let yaml = yaml.as_ref();
        let ys = yaml.display().to_string();
        let text = std::fs::read_to_string(yaml).map_err(|err| LogError::Io { path: ys.clone(), err })?;
        let v: serde_yaml_ng::Value = serde_yaml_ng::from_str(&text).map_err(yfile(format!("{ys}: not YAML")))?;
        let base = yaml.parent().map(Path::to_path_buf).unwrap_or_default();
        let root = match v.get("path").and_then(|p| p.as_str()) {
            Some(p) if Path::new(p).is_absolute() => PathBuf::from(p),
            Some(p) if !p.is_empty() => base.join(p),
            _ => base.clone(),
        };
        // A folder that moved: fall back to the yaml's own folder.
        let root = if root.is_dir() { root } else { base };
        let names: Vec<String> = match v.get("names") {
            Some(serde_yaml_ng::Value::Sequence(s)) => s.iter().map(|n| n.as_str().unwrap_or("").to_string()).collect(),
            Some(serde_yaml_ng::Value::Mapping(m)) => {
                let mut pairs: Vec<(usize, String)> = Vec::new();
                for (k, n) in m {
                    let id = k.as_u64().or_else(|| k.as_str().and_then(|s| s.parse().ok()));
                    let id = id.ok_or_else(|| yerr(format!("{ys}: names key {k:?} is not a class id")))?;
                    pairs.push((id as usize, n.as_str().unwrap_or("").to_string()));
                }
                pairs.sort();
                pairs.into_iter().map(|(_, n)| n).collect()
            }
            _ => return Err(yerr(format!("{ys}: no `names`"))),
        };
        if let Some(nc) = v.get("nc") {
            match nc.as_u64() {
                Some(n) if n as usize == names.len() => {}
                _ => {
                    return Err(yerr(format!(
                        "{ys}: nc is {} but `names` lists {} classes",
                        serde_yaml_ng::to_string(nc).unwrap_or_default().trim(),
                        names.len()
                    )))
                }
            }
        }
        let mut items = Vec::new();
        for split in SPLITS {
            let entries: Vec<String> = match v.get(split) {
                Some(serde_yaml_ng::Value::String(s)) => vec![s.clone()],
                Some(serde_yaml_ng::Value::Sequence(s)) => {
                    s.iter().filter_map(|x| x.as_str().map(String::from)).collect()
                }
                _ => continue,
            };
            for e in entries {
                let p = root.join(&e);
                let mut imgs: Vec<PathBuf> = if p.is_dir() {
                    let rd = std::fs::read_dir(&p).map_err(|err| LogError::Io {
                        path: p.display().to_string(),
                        err,
                    })?;
                    rd.filter_map(|d| d.ok().map(|d| d.path()))
                        .filter(|q| is_image(q))
                        .collect()
                } else if p.extension().is_some_and(|x| x == "txt") && p.is_file() {
                    let t = std::fs::read_to_string(&p).map_err(|err| LogError::Io {
                        path: p.display().to_string(),
                        err,
                    })?;
                    t.lines()
                        .map(str::trim)
                        .filter(|l| !l.is_empty())
                        .map(|l| root.join(l))
                        .collect()
                } else {
                    return Err(yerr(format!(
                        "{ys}: {split}: {} is neither a folder nor an image list",
                        p.display()
                    )));
                };
                imgs.sort();
                items.extend(imgs.into_iter().map(|image| YoloItem {
                    split: split.to_string(),
                    label: label_path_for(&image),
                    image,
                }));
            }
        }
        Ok(Self { root, names, items })
    }

    /// Load one item: decode the image to mono8, parse and rasterise its labels.
    pub fn load(&self, item: &YoloItem) -> Result<YoloSample, LogError> {
        let img = image::open(&item.image)
            .map_err(yfile(item.image.display()))?
            .into_luma8();
        let (w, h) = (img.width() as usize, img.height() as usize);
        let polygons = match std::fs::read_to_string(&item.label) {
            Ok(t) => parse_label_text(&t, w, h, &item.label.display().to_string())?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(err) => {
                return Err(LogError::Io {
                    path: item.label.display().to_string(),
                    err,
                })
            }
        };
        if let Some((c, _)) = polygons.iter().find(|(c, _)| *c >= self.names.len().max(1)) {
            return Err(yerr(format!(
                "{}: class {c} outside the {} names",
                item.label.display(),
                self.names.len()
            )));
        }
        let class_map = polygon::rasterize(&polygons, w, h);
        Ok(YoloSample {
            split: item.split.clone(),
            image_path: item.image.clone(),
            width: w,
            height: h,
            image: img.into_raw(),
            polygons,
            class_map,
        })
    }
}

/// Read a whole YOLO-seg dataset: every image of every split with its rasterised class map.
pub fn read_dataset(yaml: impl AsRef<Path>) -> Result<Vec<YoloSample>, LogError> {
    let ds = YoloDataset::open(yaml)?;
    ds.items.iter().map(|it| ds.load(it)).collect()
}
