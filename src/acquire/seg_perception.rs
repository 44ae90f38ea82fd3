//! Model perception: the segmentation model ([`crate::seg::Segmenter`]: letterbox →
//! SRG-YOLO or YOLO → NMS → masks, in frame pixels) on the B-mode image.

use super::perception::{PerceivedInstance, Percept, Perception, PerceptionKind};
use super::source::Frame;
use crate::seg::{Precision, Segmenter};
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

/// The shipped segmenter weights, best first: SRG-YOLO, then the plain YOLO baseline.
pub const DEFAULT_SEG_WEIGHTS: [&str; 2] = ["weights/srg-yolo11n-seg.safetensors", "weights/yolo11n-seg.safetensors"];

/// The first shipped segmenter weights that exist (with their config beside them).
pub fn find_default_seg_weights() -> Option<PathBuf> {
    DEFAULT_SEG_WEIGHTS
        .iter()
        .map(PathBuf::from)
        .find(|p| p.is_file() && p.with_extension("toml").is_file())
}

/// Perception by a segmentation model.
pub struct SegPerception {
    segmenter: Segmenter,
    weights: PathBuf,
}

impl SegPerception {
    /// Load `weights` (a file with its config beside it, or a run folder) onto `device`, prepared
    /// for inference at `precision`.
    pub fn load(weights: &Path, device: tch::Device, precision: Precision) -> Result<Self> {
        let segmenter = Segmenter::load_with(weights, device, precision)
            .with_context(|| format!("loading the segmentation model {}", weights.display()))?;
        Ok(Self {
            segmenter,
            weights: weights.to_path_buf(),
        })
    }

    pub fn segmenter(&self) -> &Segmenter {
        &self.segmenter
    }

    /// Keep instances scoring at least `conf` (default 0.25, Ultralytics' predict): lower finds
    /// more of the small partial chambers of off-axis views, and more false ones.
    pub fn with_conf(mut self, conf: f64) -> Self {
        self.segmenter.nms.conf_threshold = conf;
        self
    }

    pub fn weights(&self) -> &Path {
        &self.weights
    }
}

impl Perception for SegPerception {
    fn kind(&self) -> PerceptionKind {
        PerceptionKind::Seg
    }

    fn describe(&self) -> String {
        let c = self.segmenter.config();
        let srg = if c.srg.is_some() {
            format!(", SRG pair loop {}", crate::seg::pair_loop_simd_path())
        } else {
            String::new()
        };
        let conf = self.segmenter.nms.conf_threshold;
        let conf = if conf == crate::seg::NmsConfig::predict().conf_threshold {
            String::new()
        } else {
            format!(", conf {conf}")
        };
        format!(
            "seg ({}, {} classes, imgsz {}, {}{srg}{conf})",
            self.weights.display(),
            c.num_classes,
            c.imgsz,
            self.segmenter.layout_description()
        )
    }

    fn perceive(&mut self, frame: &Frame) -> Result<Percept> {
        let g = frame.geometry;
        let s = self.segmenter.predict(&frame.image, g.width, g.height)?;
        let instances = s
            .instances
            .into_iter()
            .map(|i| PerceivedInstance {
                class_id: i.class_id,
                score: i.score,
                box_xyxy_px: i.box_xyxy_px,
                mask: i.mask,
            })
            .collect();
        Ok(Percept {
            class_map: s.class_map,
            instances,
        })
    }
}
