//! Topic names, frame ids and message schemas of every usview MCAP file, in one place
//! (DESIGN.md "MCAP topics"). Foxglove topics carry Foxglove's protobuf schemas; our own records
//! are JSON with a `jsonschema` schema registered beside them.

/// The B-mode frame: `foxglove.RawImage`, `mono8`, `H x W`.
pub const US_IMAGE: &str = "/us/image";
/// Ground-truth class map: `foxglove.RawImage`, `mono8`, 0 background, 1 + class id.
pub const US_LABELS: &str = "/us/labels";
/// Mask outlines of the ground truth for the Image panel: `foxglove.ImageAnnotations`.
pub const US_ANNOTATIONS: &str = "/us/annotations";
/// Predicted instances (class, score, box, mask): JSON.
pub const SEG_INSTANCES: &str = "/seg/instances";
/// Outlines of the predicted masks: `foxglove.ImageAnnotations`.
pub const SEG_ANNOTATIONS: &str = "/seg/annotations";
/// Features of a view (areas, alphas, dtheta, dr, phi_all, s_position, reward terms): JSON.
pub const ANATOMY_FEATURES: &str = "/anatomy/features";
/// One environment step (action, Q-values, reward, epsilon, episode, step): JSON.
pub const RL_STEP: &str = "/rl/step";
/// Transforms world -> probe -> us_image: `foxglove.FrameTransform`, one transform per message.
pub const TF: &str = "/tf";
/// The probe pose in the world frame: `foxglove.PoseInFrame`.
pub const PROBE_POSE: &str = "/probe/pose";
/// Heart surface or points, probe, image plane: `foxglove.SceneUpdate`.
pub const SCENE: &str = "/scene";
/// Per-episode summary (success, steps, deviation level, errors): JSON.
pub const EPISODE: &str = "/episode";
/// One dataset sample (frame index, phantom seed, view kind, pose, artifacts, angles): JSON.
/// Written last among the messages of a sample.
pub const DATASET_SAMPLE: &str = "/dataset/sample";
/// Human-readable log lines: `foxglove.Log`.
pub const LOG: &str = "/log";

/// Name of the MCAP metadata record every usview file carries.
pub const METADATA_NAME: &str = "usview";

/// Coordinate frame ids used in `/tf`, `/probe/pose` and the images.
pub mod frame {
    /// The volume's physical frame (SPEC Sec. 2).
    pub const WORLD: &str = "world";
    /// The probe frame P (origin at the sector apex, +z beam, +x lateral, +y elevation).
    pub const PROBE: &str = "probe";
    /// The image frame of the Foxglove Image panel (+x right = x_P, +y down = z_P, +z = -y_P).
    pub const US_IMAGE: &str = "us_image";
}

/// How the messages of one topic are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// Foxglove protobuf message with the given full schema name (e.g. `foxglove.RawImage`).
    Protobuf(&'static str),
    /// JSON object validated by the given JSON schema.
    Json {
        schema_name: &'static str,
        schema: &'static str,
    },
}

/// A known topic and its encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TopicSpec {
    pub topic: &'static str,
    pub encoding: Encoding,
}

const SAMPLE_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"usview.DatasetSample","type":"object","properties":{"index":{"type":"integer","minimum":0,"description":"frame index = MCAP message sequence of every message of this sample"},"phantom_seed":{"type":["integer","null"]},"volume":{"type":"string"},"view":{"type":"string","enum":["a4c","near-a4c","random","acquired"]},"pose_mm_xyzw":{"type":"array","items":{"type":"number"},"minItems":7,"maxItems":7,"description":"world_from_probe: x, y, z (mm), qx, qy, qz, qw"},"angle_from_reference_deg":{"type":"number"},"plane_angle_from_reference_deg":{"type":"number"},"in_plane_angle_from_reference_deg":{"type":"number"},"render_seed":{"type":"integer"},"special_case":{"type":"boolean"},"artifacts":{"type":"object"},"visible":{"type":"array","items":{"type":"string"}}},"required":["index","view"]}"#;
const INSTANCES_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"usview.SegInstances","type":"object","properties":{"instances":{"type":"array","items":{"type":"object","properties":{"class":{"type":"integer"},"name":{"type":"string"},"score":{"type":"number"},"box_xyxy":{"type":"array","items":{"type":"number"}},"polygon":{"type":"array","items":{"type":"number"}},"rle":{"type":"array","items":{"type":"integer"}}},"required":["class","score"]}}}}"#;
const FEATURES_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"usview.AnatomyFeatures","type":"object","description":"features of one view (SPEC Sec. 3) and the reward terms (SPEC Sec. 5)","properties":{"areas":{"type":"object"},"alphas":{"type":"object"},"dtheta":{"type":"object"},"dr":{"type":"object"},"phi_all":{"type":"number"},"s_position":{"type":"number"},"reward":{"type":"object"}}}"#;
const RL_STEP_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"usview.RlStep","type":"object","properties":{"episode":{"type":"integer"},"step":{"type":"integer"},"action":{"type":["integer","null"],"description":"null on the last frame of an acquisition episode"},"q_values":{"type":"array","items":{"type":"number"}},"reward":{"type":"number"},"epsilon":{"type":"number"}}}"#;
const EPISODE_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"usview.Episode","type":"object","properties":{"episode":{"type":"integer"},"success":{"type":"boolean"},"steps":{"type":"integer"},"deviation_level":{"type":"string"},"plane_error_deg":{"type":"number"},"in_plane_error_deg":{"type":"number"}}}"#;

/// Every topic a usview file may carry. Writers refuse topics outside this table, so a new
/// topic is added here (with its schema) and nowhere else.
pub const TOPICS: &[TopicSpec] = &[
    TopicSpec {
        topic: US_IMAGE,
        encoding: Encoding::Protobuf("foxglove.RawImage"),
    },
    TopicSpec {
        topic: US_LABELS,
        encoding: Encoding::Protobuf("foxglove.RawImage"),
    },
    TopicSpec {
        topic: US_ANNOTATIONS,
        encoding: Encoding::Protobuf("foxglove.ImageAnnotations"),
    },
    TopicSpec {
        topic: SEG_ANNOTATIONS,
        encoding: Encoding::Protobuf("foxglove.ImageAnnotations"),
    },
    TopicSpec {
        topic: TF,
        encoding: Encoding::Protobuf("foxglove.FrameTransform"),
    },
    TopicSpec {
        topic: PROBE_POSE,
        encoding: Encoding::Protobuf("foxglove.PoseInFrame"),
    },
    TopicSpec {
        topic: SCENE,
        encoding: Encoding::Protobuf("foxglove.SceneUpdate"),
    },
    TopicSpec {
        topic: LOG,
        encoding: Encoding::Protobuf("foxglove.Log"),
    },
    TopicSpec {
        topic: SEG_INSTANCES,
        encoding: Encoding::Json {
            schema_name: "usview.SegInstances",
            schema: INSTANCES_SCHEMA,
        },
    },
    TopicSpec {
        topic: ANATOMY_FEATURES,
        encoding: Encoding::Json {
            schema_name: "usview.AnatomyFeatures",
            schema: FEATURES_SCHEMA,
        },
    },
    TopicSpec {
        topic: RL_STEP,
        encoding: Encoding::Json {
            schema_name: "usview.RlStep",
            schema: RL_STEP_SCHEMA,
        },
    },
    TopicSpec {
        topic: EPISODE,
        encoding: Encoding::Json {
            schema_name: "usview.Episode",
            schema: EPISODE_SCHEMA,
        },
    },
    TopicSpec {
        topic: DATASET_SAMPLE,
        encoding: Encoding::Json {
            schema_name: "usview.DatasetSample",
            schema: SAMPLE_SCHEMA,
        },
    },
];

/// The spec of a known topic.
pub fn spec(topic: &str) -> Option<&'static TopicSpec> {
    TOPICS.iter().find(|t| t.topic == topic)
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn json_schemas_parse_and_topics_are_unique() {
        let mut seen = std::collections::HashSet::new();
        for t in TOPICS {
            assert!(seen.insert(t.topic), "duplicate topic {}", t.topic);
            if let Encoding::Json { schema, .. } = t.encoding {
                let v: serde_json::Value = serde_json::from_str(schema).expect(t.topic);
                assert_eq!(v["type"], "object");
            }
        }
        assert!(spec(US_IMAGE).is_some() && spec("/nope").is_none());
    }
}
