//! Our own JSON records (schemas in [`super::topics`]): the per-sample dataset record.

use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// How a dataset view was drawn (docs/design.md `simulate --views`).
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
    /// Seed of the generated phantom, `None` for a loaded volume (then absent). A decimal string
    /// in JSON ([`u64_string`]); old files' numbers are read too.
    #[serde(default, with = "opt_u64_string", skip_serializing_if = "Option::is_none")]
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
    /// Seed given to the renderer for this sample: any u64, so a decimal string in JSON
    /// ([`u64_string`]: JavaScript readers round numbers above 2^53); old files' numbers are read too.
    #[serde(default, with = "u64_string")]
    pub render_seed: u64,
    #[serde(default)]
    pub special_case: bool,
    /// What the renderer applied (the renderer's `Artifacts` as a JSON object); not written when
    /// null (frames of sources without a renderer record).
    #[serde(default, skip_serializing_if = "serde_json::Value::is_null")]
    pub artifacts: serde_json::Value,
    /// Names of the visible entities of `c_in` in the label slice.
    #[serde(default)]
    pub visible: Vec<String>,
    /// Where the frame comes from, beyond the file it is in: the closed-loop episode and step of
    /// an `acquire` frame, the file and frame of a `merge-data` input. Absent in `simulate` files.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<SampleSource>,
    /// Cardiac phase of the frame (resting cycle, 0 = end-diastole) when the heart beats.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cardiac_phase: Option<f64>,
}

/// Provenance of a dataset frame ([`SampleRecord::source`]); every field is optional and absent
/// fields are not written.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleSource {
    /// The command that rendered the frame (`simulate`, `acquire`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command: Option<String>,
    /// `acquire`: the episode of the run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode: Option<u32>,
    /// `acquire`: the step of the episode (0 = the initial view).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step: Option<u32>,
    /// `acquire`: the perception that chose the actions (`labels`, `seg`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perception: Option<String>,
    /// `merge-data`: the input file (its name) and the frame's index there.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file_index: Option<u32>,
}

/// Serde for a `u64` that may exceed 2^53 (seeds): written as a decimal string, read from a
/// string or a number (files written before the string form). JavaScript JSON parsers (Foxglove)
/// round numbers above 2^53; the string keeps every digit. Use with `#[serde(with = "u64_string")]`.
pub mod u64_string {
    use super::*;

    pub fn serialize<S: Serializer>(v: &u64, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(v)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<u64, D::Error> {
        d.deserialize_any(U64Visitor)
    }

    pub(super) struct U64Visitor;

    impl serde::de::Visitor<'_> for U64Visitor {
        type Value = u64;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("an unsigned 64-bit integer or its decimal string")
        }
        fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<u64, E> {
            Ok(v)
        }
        fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<u64, E> {
            u64::try_from(v).map_err(|_| E::custom(format!("negative seed {v}")))
        }
        fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<u64, E> {
            v.parse()
                .map_err(|_| E::custom(format!("{v:?} is not an unsigned 64-bit integer")))
        }
    }
}

/// [`u64_string`] for an `Option<u64>`: `None` is `null` (or, with `skip_serializing_if`, absent).
pub mod opt_u64_string {
    use super::*;

    pub fn serialize<S: Serializer>(v: &Option<u64>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            Some(v) => s.collect_str(v),
            None => s.serialize_none(),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<u64>, D::Error> {
        struct Opt;
        impl<'de> serde::de::Visitor<'de> for Opt {
            type Value = Option<u64>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("null, an unsigned 64-bit integer or its decimal string")
            }
            fn visit_none<E: serde::de::Error>(self) -> Result<Self::Value, E> {
                Ok(None)
            }
            fn visit_unit<E: serde::de::Error>(self) -> Result<Self::Value, E> {
                Ok(None)
            }
            fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
                d.deserialize_any(u64_string::U64Visitor).map(Some)
            }
        }
        d.deserialize_option(Opt)
    }
}
