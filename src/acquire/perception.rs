//! Perception: a frame → the segmentation the features are computed from. [`LabelsPerception`]
//! is the ideal-perception ablation (the ground-truth label slice, `--perception labels`);
//! [`SegPerception`](super::SegPerception) runs the segmentation model on the B-mode image.

use super::source::Frame;
use crate::anatomy::{FeatureExtractor, MaskRef, ViewFeatures};
use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// Which perception drives the loop (`--perception`).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PerceptionKind {
    /// The segmentation model (SRG-YOLO or plain YOLO) on the B-mode image.
    Seg,
    /// Ideal perception: the ground-truth label slice of the simulator.
    Labels,
}

impl PerceptionKind {
    pub fn name(self) -> &'static str {
        match self {
            PerceptionKind::Seg => "seg",
            PerceptionKind::Labels => "labels",
        }
    }
}

/// One instance a segmenter found (in frame pixels).
#[derive(Debug, Clone, PartialEq)]
pub struct PerceivedInstance {
    pub class_id: usize,
    pub score: f32,
    /// `[x1, y1, x2, y2]` in frame pixels.
    pub box_xyxy_px: [f32; 4],
    /// Row-major `H x W` mask, nonzero inside.
    pub mask: Vec<u8>,
}

/// What perception made of a frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Percept {
    /// Row-major class map (0 background, 1 + class id) for display and logs.
    pub class_map: Vec<u8>,
    /// Instances with masks (segmenters); empty for a class-map perception. When present, the
    /// features use the per-class union of the masks (spec §3), not the class map.
    pub instances: Vec<PerceivedInstance>,
}

impl Percept {
    /// Features of the percept: the union of the instance masks per class when there are
    /// instances, else the class map.
    pub fn features(&self, extractor: &mut FeatureExtractor) -> Result<ViewFeatures> {
        if self.instances.is_empty() {
            return Ok(extractor.from_class_map(&self.class_map)?);
        }
        let masks: Vec<(usize, MaskRef<'_>)> = self
            .instances
            .iter()
            .map(|i| (i.class_id, MaskRef::Bytes(&i.mask)))
            .collect();
        Ok(extractor.from_instances(&masks)?)
    }
}

/// Turns a frame into a [`Percept`].
pub trait Perception {
    /// `labels`, `seg`, ... (written into the logs).
    fn kind(&self) -> PerceptionKind;
    /// One line describing the perception (model and weights) for the run header.
    fn describe(&self) -> String;
    fn perceive(&mut self, frame: &Frame) -> Result<Percept>;
    /// The frame size (H = W, pixels) the perception works at without resampling, if it has one.
    fn input_size(&self) -> Option<usize> {
        None
    }
    /// The path `--precision auto` picked for a segmenter (`src/seg/auto.rs`), logged so that a
    /// replay runs the same one.
    fn auto_path(&self) -> Option<&'static str> {
        None
    }
    /// The re-checks of `--threads auto` during the run.
    fn thread_rechecks(&self) -> &[super::seg_perception::ThreadRecheck] {
        &[]
    }
}

/// Ideal perception: the frame's ground-truth class map.
#[derive(Debug, Default, Clone, Copy)]
pub struct LabelsPerception;

impl Perception for LabelsPerception {
    fn kind(&self) -> PerceptionKind {
        PerceptionKind::Labels
    }
    fn describe(&self) -> String {
        "labels (ideal perception: the simulator's label slice)".into()
    }
    fn perceive(&mut self, frame: &Frame) -> Result<Percept> {
        let Some(labels) = &frame.labels else {
            bail!("labels perception needs a simulated image source (this frame has no ground truth)");
        };
        Ok(Percept {
            class_map: labels.clone(),
            instances: Vec::new(),
        })
    }
}
