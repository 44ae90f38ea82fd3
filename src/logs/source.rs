//! Any dataset a command reads: a usview MCAP file or an Ultralytics `data.yaml`, as one
//! stream of [`DatasetFrame`]s.

use super::yolo::YoloDataset;
use super::{DatasetFrame, DatasetReader, LogError, Truncation};
use crate::sim::SectorGeometry;
use std::path::Path;

/// A dataset opened from a path: `.yaml` / `.yml` is a YOLO-seg folder, anything else an MCAP.
pub enum DatasetSource {
    Mcap(Box<DatasetReader>),
    Yolo {
        dataset: YoloDataset,
        next: usize,
        geometry: Option<SectorGeometry>,
    },
}

impl DatasetSource {
    /// Open every frame of `path` (all splits of a YOLO dataset).
    pub fn open(path: impl AsRef<Path>) -> Result<Self, LogError> {
        Self::open_split(path, None)
    }

    /// Open `path`; for a YOLO dataset keep only `split` (`train`, `val` or `test`) when given.
    /// The split is ignored for MCAP files (a file is one split).
    pub fn open_split(path: impl AsRef<Path>, split: Option<&str>) -> Result<Self, LogError> {
        let path = path.as_ref();
        let is_yaml = path.extension().is_some_and(|e| e == "yaml" || e == "yml");
        if !is_yaml {
            return Ok(Self::Mcap(Box::new(DatasetReader::open(path)?)));
        }
        let mut dataset = YoloDataset::open(path)?;
        if let Some(s) = split {
            dataset.items.retain(|it| it.split == s);
        }
        Ok(Self::Yolo {
            dataset,
            next: 0,
            geometry: None,
        })
    }

    /// Sector geometry: from the MCAP metadata, or for YOLO images the spec §2 defaults
    /// (depth, opening angle, top-centre apex) at the size of the first image (`None` before
    /// the first frame was read).
    pub fn geometry(&self) -> Option<SectorGeometry> {
        match self {
            Self::Mcap(r) => Some(*r.geometry()),
            Self::Yolo { geometry, .. } => *geometry,
        }
    }

    /// Number of frames when known up front (YOLO datasets).
    pub fn len_hint(&self) -> Option<usize> {
        match self {
            Self::Mcap(_) => None,
            Self::Yolo { dataset, .. } => Some(dataset.items.len()),
        }
    }

    /// Set when an MCAP input was cut short (final once iteration ended).
    pub fn truncation(&self) -> Option<Truncation> {
        match self {
            Self::Mcap(r) => r.truncation(),
            Self::Yolo { .. } => None,
        }
    }
}

impl Iterator for DatasetSource {
    type Item = Result<DatasetFrame, LogError>;

    fn next(&mut self) -> Option<Self::Item> {
        match self {
            Self::Mcap(r) => r.next(),
            Self::Yolo {
                dataset,
                next,
                geometry,
            } => {
                let item = dataset.items.get(*next)?;
                let index = *next as u32;
                *next += 1;
                let s = match dataset.load(item) {
                    Ok(s) => s,
                    Err(e) => {
                        *next = dataset.items.len();
                        return Some(Err(e));
                    }
                };
                let g = *geometry.get_or_insert(SectorGeometry {
                    height: s.height,
                    width: s.width,
                    ..Default::default()
                });
                if (s.width, s.height) != (g.width, g.height) {
                    *next = dataset.items.len();
                    return Some(Err(LogError::Yolo(format!(
                        "{}: image is {}x{}, the dataset's first image {}x{}",
                        s.image_path.display(),
                        s.width,
                        s.height,
                        g.width,
                        g.height
                    ))));
                }
                Some(Ok(DatasetFrame {
                    index,
                    log_time_ns: 0,
                    width: s.width,
                    height: s.height,
                    image: s.image,
                    labels: Some(s.class_map),
                    pose: None,
                    phantom_seed: None,
                    view: None,
                    artifacts: serde_json::Value::Null,
                    sample: None,
                }))
            }
        }
    }
}
