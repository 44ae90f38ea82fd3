//! Our own JSON records (schemas in [`super::topics`]): the per-sample dataset record.

use serde::{Deserialize, Serialize};

/// How a dataset view was drawn (DESIGN.md `simulate --views`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ViewKind {
    /// The reference A4C pose composed with a random rotation of at most 3 deg.
    A4c,
    /// The reference pose composed with a random rotation of at most 30 deg.
    NearA4c,
    /// Any orientation about the apical window showing at least 2 of LV/RV/LA/RA.
    Random,
    /// A frame of a closed-loop acquisition run.
    Acquired,
}

impl ViewKind {
    pub fn as_str(self) -> &'static str {
        match self {
            ViewKind::A4c => "a4c",
            ViewKind::NearA4c => "near-a4c",
            ViewKind::Random => "random",
            ViewKind::Acquired => "acquired",
        }
    }
}

impl std::fmt::Display for ViewKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// `/dataset/sample`: one sample of a dataset, written after the sample's other messages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleRecord {
    /// Frame index (= the MCAP `sequence` of every message of the sample).
    pub index: u32,
    /// Seed of the generated phantom, `None` for a loaded volume.
    #[serde(default)]
    pub phantom_seed: Option<u64>,
    /// Volume name (file stem or `phantom-<seed>`).
    #[serde(default)]
    pub volume: String,
    pub view: ViewKind,
    /// `world_from_probe` as `[x, y, z (mm), qx, qy, qz, qw]`.
    pub pose_mm_xyzw: [f64; 7],
    /// Rotation angle between this pose and the reference A4C pose (deg).
    #[serde(default)]
    pub angle_from_reference_deg: f64,
    /// Angle between the image-plane normals of this and the reference pose (deg).
    #[serde(default)]
    pub plane_angle_from_reference_deg: f64,
    /// In-plane rotation error against the reference pose (deg).
    #[serde(default)]
    pub in_plane_angle_from_reference_deg: f64,
    /// Seed given to the renderer for this sample.
    #[serde(default)]
    pub render_seed: u64,
    #[serde(default)]
    pub special_case: bool,
    /// What the renderer applied (free-form JSON object from the renderer).
    #[serde(default)]
    pub artifacts: serde_json::Value,
    /// Names of the visible entities of `c_in` in the label slice.
    #[serde(default)]
    pub visible: Vec<String>,
}
