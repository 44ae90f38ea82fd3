//! Topic names, frame ids and message schemas of every usview MCAP file, in one place
//! (docs/design.md "MCAP topics"). Foxglove topics carry Foxglove's protobuf schemas; our own records
//! are JSON with a `jsonschema` schema registered beside them.

use std::sync::LazyLock;

/// The B-mode frame: `foxglove.RawImage`, `mono8`, `H x W`.
pub const US_IMAGE: &str = "/us/image";
/// Ground-truth class map: `foxglove.RawImage`, `mono8`, 0 background, 1 + class id (for
/// machines: it shows as a black image).
pub const US_LABELS: &str = "/us/labels";
/// The same class map in colour, for people: `foxglove.RawImage`, `rgb8`, each class in its
/// annotation colour ([`super::class_color`]), background black.
pub const US_LABELS_RGB: &str = "/us/labels_rgb";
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
/// Heart surface, reference plane, probe and the B-mode image in its plane: `foxglove.SceneUpdate`.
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
    /// The volume's physical frame (spec §2).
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

/// Helpers that build the JSON schemas. Every object declares its `properties` and
/// `additionalProperties: false`, every `type` is one string, every array has `items`: the JSON
/// schema rules of the Foxglove viewer (its `parseJsonSchema` rejects `{"type": "object"}` without
/// properties and type arrays such as `["integer", "null"]`). Optional fields are absent from a
/// message rather than `null`.
mod schema {
    use serde_json::{json, Map, Value};

    pub(super) fn num(description: &str) -> Value {
        described(json!({"type": "number"}), description)
    }
    pub(super) fn int(description: &str) -> Value {
        described(
            json!({"type": "integer", "minimum": 0, "maximum": MAX_SAFE_INTEGER}),
            description,
        )
    }
    pub(super) fn string(description: &str) -> Value {
        described(json!({"type": "string"}), description)
    }
    pub(super) fn boolean(description: &str) -> Value {
        described(json!({"type": "boolean"}), description)
    }
    pub(super) fn one_of(values: &[&str], description: &str) -> Value {
        described(json!({"type": "string", "enum": values}), description)
    }
    /// A `u64` that may exceed 2^53, as its decimal string (`logs::u64_string`).
    pub(super) fn u64_string(description: &str) -> Value {
        described(json!({"type": "string", "pattern": "^[0-9]{1,20}$"}), description)
    }
    pub(super) fn array(items: Value, description: &str) -> Value {
        described(json!({"type": "array", "items": items}), description)
    }
    pub(super) fn pose(description: &str) -> Value {
        described(
            json!({"type": "array", "items": {"type": "number"}, "minItems": 7, "maxItems": 7}),
            description,
        )
    }
    /// An object with the given properties; `required` are always written.
    pub(super) fn object(props: Vec<(&str, Value)>, required: &[&str], description: &str) -> Value {
        let mut m = Map::new();
        for (k, v) in props {
            m.insert(k.to_string(), v);
        }
        for r in required {
            assert!(m.contains_key(*r), "required {r} is not a property");
        }
        described(
            json!({"type": "object", "properties": m, "required": required, "additionalProperties": false}),
            description,
        )
    }
    /// An object keyed by `keys`, every value of schema `value`.
    pub(super) fn keyed(keys: &[String], value: Value, required: bool, description: &str) -> Value {
        let props = keys.iter().map(|k| (k.as_str(), value.clone())).collect();
        let req: Vec<&str> = if required {
            keys.iter().map(|k| k.as_str()).collect()
        } else {
            Vec::new()
        };
        object(props, &req, description)
    }
    /// A root schema (`$schema`, `title`).
    pub(super) fn root(title: &str, mut body: Value) -> String {
        if let Value::Object(m) = &mut body {
            m.insert("$schema".into(), json!("https://json-schema.org/draft/2020-12/schema"));
            m.insert("title".into(), json!(title));
        }
        body.to_string()
    }
    fn described(mut v: Value, description: &str) -> Value {
        if !description.is_empty() {
            v["description"] = json!(description);
        }
        v
    }
    /// Largest integer a JavaScript number holds exactly (2^53 - 1).
    pub(super) const MAX_SAFE_INTEGER: u64 = (1 << 53) - 1;
}

/// Largest integer a JavaScript JSON reader (the Foxglove viewer) holds exactly: 2^53 - 1. Every
/// integer of our JSON records stays at or below it; larger values (seeds) are decimal strings.
pub const MAX_SAFE_INTEGER: u64 = schema::MAX_SAFE_INTEGER;

fn entity_names() -> Vec<String> {
    crate::anatomy::Entity::ALL
        .iter()
        .map(|e| e.name().to_string())
        .collect()
}

fn pair_keys() -> Vec<String> {
    crate::anatomy::a4c::P_TAR
        .iter()
        .map(|&p| crate::anatomy::a4c::pair_key(p))
        .collect()
}

static SAMPLE_SCHEMA: LazyLock<String> = LazyLock::new(|| {
    use schema::*;
    let artifacts = object(
        vec![
            ("lung_shadow", num("lung shadow strength (0 = off)")),
            (
                "lung_angle_deg",
                num("width of the lung wedge from the left sector edge"),
            ),
            ("lung_pleura_depth_mm", num("pleura depth at the left sector edge")),
            ("low_contrast", num("low-contrast strength (0 = off)")),
            ("dropout", num("lateral dropout strength (0 = off)")),
            (
                "dropout_side",
                one_of(&["none", "left", "right", "both", "random"], "edge(s) that lost signal"),
            ),
            ("clutter", num("near-field clutter strength (0 = off)")),
            ("gain_db", num("gain change on top of the configured gain")),
        ],
        &[
            "lung_shadow",
            "lung_angle_deg",
            "lung_pleura_depth_mm",
            "low_contrast",
            "dropout",
            "dropout_side",
            "clutter",
            "gain_db",
        ],
        "the Special Case artifacts the renderer applied; absent when the frame has no renderer record",
    );
    let source = object(
        vec![
            (
                "command",
                string("the command that rendered the frame (simulate, acquire)"),
            ),
            ("episode", int("acquire: the episode of the run")),
            ("step", int("acquire: the step of the episode (0 = the initial view)")),
            (
                "perception",
                one_of(&["labels", "seg"], "acquire: the perception that chose the actions"),
            ),
            ("file", string("merge-data: the input file")),
            ("file_index", int("merge-data: the frame's index in the input file")),
        ],
        &[],
        "provenance beyond the file (absent in simulate files)",
    );
    root(
        "usview.DatasetSample",
        object(
            vec![
                (
                    "index",
                    int("frame index = MCAP message sequence of every message of this sample"),
                ),
                (
                    "phantom_seed",
                    u64_string("seed of the generated phantom; absent for a loaded volume"),
                ),
                ("volume", string("volume name (file stem or phantom-<seed>)")),
                (
                    "view",
                    one_of(&["a4c", "near-a4c", "random", "acquired"], "how the view was drawn"),
                ),
                ("pose_mm_xyzw", pose("world_from_probe: x, y, z (mm), qx, qy, qz, qw")),
                (
                    "angle_from_reference_deg",
                    num("rotation angle to the reference A4C pose"),
                ),
                (
                    "plane_angle_from_reference_deg",
                    num("angle between the image-plane normals"),
                ),
                ("in_plane_angle_from_reference_deg", num("in-plane rotation error")),
                (
                    "render_seed",
                    u64_string("seed given to the renderer (a u64, hence a string)"),
                ),
                (
                    "special_case",
                    boolean("the renderer draws the special-case difficulties"),
                ),
                ("artifacts", artifacts),
                (
                    "visible",
                    array(json_string(), "visible entities of c_in in the label slice"),
                ),
                ("source", source),
                (
                    "cardiac_phase",
                    num("cardiac phase of the frame on a beating heart (resting cycle, 0 = end-diastole, 0.35 = end-systole)"),
                ),
            ],
            &[
                "index",
                "volume",
                "view",
                "pose_mm_xyzw",
                "angle_from_reference_deg",
                "plane_angle_from_reference_deg",
                "in_plane_angle_from_reference_deg",
                "render_seed",
                "special_case",
                "visible",
            ],
            "one dataset sample, written last among the messages of its frame",
        ),
    )
});

fn json_string() -> serde_json::Value {
    serde_json::json!({"type": "string"})
}

fn json_number() -> serde_json::Value {
    serde_json::json!({"type": "number"})
}

static INSTANCES_SCHEMA: LazyLock<String> = LazyLock::new(|| {
    use schema::*;
    let instance = object(
        vec![
            ("class", int("segmentation class id")),
            ("name", string("entity name")),
            ("score", num("confidence")),
            ("box_xyxy", array(json_number(), "box x0, y0, x1, y1 (pixels)")),
            ("polygon", array(json_number(), "outline x, y, x, y, ... (pixels)")),
            (
                "rle",
                array(serde_json::json!({"type": "integer", "minimum": 0}), "run lengths"),
            ),
        ],
        &["class", "score"],
        "",
    );
    root(
        "usview.SegInstances",
        object(
            vec![("instances", array(instance, "predicted instances"))],
            &["instances"],
            "",
        ),
    )
});

static FEATURES_SCHEMA: LazyLock<String> = LazyLock::new(|| {
    use schema::*;
    let names = entity_names();
    let pairs = pair_keys();
    let reward = object(
        vec![
            ("r_in", num("area-ratio consistency of c_in, in [0, 1]")),
            ("r_ex", num("minus the weighted mean area ratio of c_ex, <= 0")),
            ("phi_term", num("|phi_all| (rad)")),
            ("s_position", num("position consistency with the priors, in [0, 1]")),
            ("total", num("the reward")),
        ],
        &["r_in", "r_ex", "phi_term", "s_position", "total"],
        "reward terms (spec §5)",
    );
    let ground_truth = object(
        vec![
            (
                "visible",
                array(json_string(), "visible c_in entities of the label slice"),
            ),
            ("phi_all", num("phi_all of the label slice (rad)")),
            ("success", boolean("spec §6 success test on the label slice")),
        ],
        &["visible", "phi_all", "success"],
        "ground truth of the frame (simulation only)",
    );
    let int_any = serde_json::json!({"type": "integer", "minimum": 0, "maximum": MAX_SAFE_INTEGER});
    root(
        "usview.AnatomyFeatures",
        object(
            vec![
                ("episode", int("")),
                ("step", int("actions taken before this frame in the episode")),
                ("source", one_of(&["labels", "seg"], "the perception")),
                ("areas", keyed(&names, int_any, true, "pixel count per entity")),
                ("visible", array(json_string(), "visible entities of c_in")),
                (
                    "alphas",
                    keyed(&names, json_number(), true, "S_c / S_LV per entity (0 without LV)"),
                ),
                (
                    "theta",
                    keyed(
                        &names,
                        json_number(),
                        false,
                        "mean polar angle per visible entity (rad)",
                    ),
                ),
                (
                    "r",
                    keyed(
                        &names,
                        json_number(),
                        false,
                        "mean normalised radius per visible entity",
                    ),
                ),
                (
                    "dtheta",
                    keyed(
                        &pairs,
                        json_number(),
                        false,
                        "pair offsets of P_tar (rad); absent when undefined",
                    ),
                ),
                (
                    "dr",
                    keyed(
                        &pairs,
                        json_number(),
                        false,
                        "pair radius offsets; absent when undefined",
                    ),
                ),
                ("phi_all", num("global polar angle of c_in (rad)")),
                ("s_position", num("position consistency with the priors")),
                ("reward", reward),
                ("ground_truth", ground_truth),
                (
                    "cardiac_phase",
                    num("cardiac phase of the frame on a beating heart (resting cycle, 0 = end-diastole)"),
                ),
            ],
            &[
                "episode",
                "step",
                "source",
                "areas",
                "visible",
                "alphas",
                "theta",
                "r",
                "dtheta",
                "dr",
                "phi_all",
                "s_position",
                "reward",
            ],
            "features of one view (spec §3) and the reward terms (spec §5)",
        ),
    )
});

static RL_STEP_SCHEMA: LazyLock<String> = LazyLock::new(|| {
    use schema::*;
    let timing = object(
        vec![
            ("robot_ms", num("waiting for the robot and reading its pose")),
            ("image_ms", num("grabbing (rendering) the frame")),
            ("perception_ms", num("segmentation or the label lookup")),
            ("policy_ms", num("features, state, Q-values and the action")),
            ("log_ms", num("handing the frame to the log writer")),
        ],
        &["robot_ms", "image_ms", "perception_ms", "policy_ms", "log_ms"],
        "wall time of the stages of this loop iteration",
    );
    root(
        "usview.RlStep",
        object(
            vec![
                ("episode", int("")),
                ("step", int("actions taken before this frame in the episode")),
                ("frame", int("global frame index (= MCAP sequence)")),
                (
                    "action",
                    int("the action chosen on this frame (0-6); absent on the stop frame"),
                ),
                ("action_label", string("the action's name; absent on the stop frame")),
                ("q_values", array(json_number(), "Q-value per action")),
                ("reward", num("reward of this frame's view")),
                ("epsilon", num("always 0: greedy policy")),
                ("state", array(json_number(), "the 7-value state (spec §5)")),
                ("holds", int("consecutive holds before this frame")),
                (
                    "refused",
                    string("why the robot refused this frame's command; absent when accepted"),
                ),
                (
                    "hold_vetoed",
                    boolean("the agent chose hold on a view perceived as not acquired and --stop-check perceived took its best move instead; absent otherwise"),
                ),
                (
                    "stop",
                    one_of(&["holds", "horizon"], "set on the last frame of an episode"),
                ),
                ("t_s", num("seconds since the episode started")),
                (
                    "pose_mm_xyzw",
                    pose("measured probe pose: x, y, z (mm), qx, qy, qz, qw"),
                ),
                ("timing", timing),
            ],
            &[
                "episode",
                "step",
                "frame",
                "q_values",
                "reward",
                "epsilon",
                "state",
                "holds",
                "t_s",
                "pose_mm_xyzw",
                "timing",
            ],
            "one frame of the closed loop",
        ),
    )
});

static EPISODE_SCHEMA: LazyLock<String> = LazyLock::new(|| {
    use schema::*;
    root(
        "usview.Episode",
        object(
            vec![
                ("episode", int("")),
                ("volume", string("phantom-<seed> or the volume's file name")),
                (
                    "phantom_seed",
                    u64_string("seed of the generated phantom; absent for a loaded volume"),
                ),
                (
                    "deviation_level",
                    one_of(&["mild", "moderate", "severe"], "of the initial view"),
                ),
                ("success", boolean("spec §6 success at the stop")),
                ("perceived_success", boolean("the same test on the perceived view")),
                ("ground_truth", boolean("success and level come from the ground truth")),
                ("steps", int("actions taken, the final holds included")),
                ("frames", int("frames perceived (steps + 1)")),
                ("stop", one_of(&["holds", "horizon"], "why the episode ended")),
                ("time_s", num("wall time from placing the probe to the stop")),
                ("loop_hz", num("frames per second of the loop")),
                (
                    "plane_error_deg",
                    num("angle between the final and reference image planes"),
                ),
                ("in_plane_error_deg", num("in-plane error at the stop")),
                ("initial_plane_error_deg", num("plane error of the initial view")),
                ("refused", int("commands the robot refused")),
                ("episode_return", num("sum of the rewards")),
                ("first_frame", int("first global frame index of the episode")),
                ("initial_pose_mm_xyzw", pose("")),
                ("final_pose_mm_xyzw", pose("")),
                (
                    "render_seed",
                    u64_string("speckle / artifact seed of the episode (a u64, hence a string)"),
                ),
                (
                    "sim_time_s",
                    num("acquisition time on the simulated clock of a beating-heart run"),
                ),
            ],
            &[
                "episode",
                "volume",
                "deviation_level",
                "success",
                "perceived_success",
                "ground_truth",
                "steps",
                "frames",
                "stop",
                "time_s",
                "loop_hz",
                "refused",
                "episode_return",
                "first_frame",
                "initial_pose_mm_xyzw",
                "final_pose_mm_xyzw",
                "render_seed",
            ],
            "summary of one finished episode",
        ),
    )
});

/// Every topic a usview file may carry. Writers refuse topics outside this table, so a new
/// topic is added here (with its schema) and nowhere else.
pub static TOPICS: LazyLock<Vec<TopicSpec>> = LazyLock::new(|| {
    vec![
        TopicSpec {
            topic: US_IMAGE,
            encoding: Encoding::Protobuf("foxglove.RawImage"),
        },
        TopicSpec {
            topic: US_LABELS,
            encoding: Encoding::Protobuf("foxglove.RawImage"),
        },
        TopicSpec {
            topic: US_LABELS_RGB,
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
                schema: INSTANCES_SCHEMA.as_str(),
            },
        },
        TopicSpec {
            topic: ANATOMY_FEATURES,
            encoding: Encoding::Json {
                schema_name: "usview.AnatomyFeatures",
                schema: FEATURES_SCHEMA.as_str(),
            },
        },
        TopicSpec {
            topic: RL_STEP,
            encoding: Encoding::Json {
                schema_name: "usview.RlStep",
                schema: RL_STEP_SCHEMA.as_str(),
            },
        },
        TopicSpec {
            topic: EPISODE,
            encoding: Encoding::Json {
                schema_name: "usview.Episode",
                schema: EPISODE_SCHEMA.as_str(),
            },
        },
        TopicSpec {
            topic: DATASET_SAMPLE,
            encoding: Encoding::Json {
                schema_name: "usview.DatasetSample",
                schema: SAMPLE_SCHEMA.as_str(),
            },
        },
    ]
});

/// The spec of a known topic.
pub fn spec(topic: &str) -> Option<&'static TopicSpec> {
    TOPICS.iter().find(|t| t.topic == topic)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::Value;

    /// The Foxglove viewer's JSON-schema rules (its `parseJsonSchema`): objects declare
    /// `properties`, `type` is one string, arrays have `items` that are not arrays.
    fn viewer_accepts(s: &Value, path: &str) -> Result<(), String> {
        match s["type"].as_str() {
            Some("object") => {
                let props = s["properties"]
                    .as_object()
                    .ok_or_else(|| format!("{path}: object without properties"))?;
                for (k, v) in props {
                    viewer_accepts(v, &format!("{path}.{k}"))?;
                }
                Ok(())
            }
            Some("array") => match s["items"]["type"].as_str() {
                Some("array") | None => Err(format!("{path}: array items {}", s["items"])),
                Some(_) => viewer_accepts(&s["items"], &format!("{path}[]")),
            },
            Some("string" | "number" | "integer" | "boolean") => Ok(()),
            _ => Err(format!("{path}: unsupported type {}", s["type"])),
        }
    }

    #[test]
    fn json_schemas_parse_and_topics_are_unique() {
        let mut seen = std::collections::HashSet::new();
        for t in TOPICS.iter() {
            assert!(seen.insert(t.topic), "duplicate topic {}", t.topic);
            if let Encoding::Json { schema, schema_name } = t.encoding {
                let v: Value = serde_json::from_str(schema).expect(t.topic);
                assert_eq!(v["type"], "object");
                assert_eq!(v["title"], schema_name);
                viewer_accepts(&v, t.topic).unwrap();
            }
        }
        assert!(spec(US_IMAGE).is_some() && spec(US_LABELS_RGB).is_some() && spec("/nope").is_none());
    }

    #[test]
    fn the_rules_reject_what_the_viewer_rejects() {
        let bad = [
            r#"{"type":"object"}"#,
            r#"{"type":"object","properties":{"a":{"type":["integer","null"]}}}"#,
            r#"{"type":"object","properties":{"a":{"type":"object"}}}"#,
            r#"{"type":"object","properties":{"a":{"type":"array"}}}"#,
            r#"{"type":"object","properties":{"a":{"type":"null"}}}"#,
        ];
        for b in bad {
            assert!(viewer_accepts(&serde_json::from_str(b).unwrap(), "").is_err(), "{b}");
        }
    }
}
