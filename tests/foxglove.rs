//! What a Foxglove user sees: every message of a real `acquire` run log and of a real `simulate`
//! dataset satisfies its schema under the Foxglove viewer's acceptance rules (a small validator
//! below: the JSON-schema rules of the viewer's `parseJsonSchema` plus conformance of each
//! message, integers within 2^53), every message's timestamp is its log time, seeds above 2^53
//! survive as strings, `/us/labels_rgb` colours the class map, `/scene` carries the image in its
//! plane; Foxglove's own JavaScript readers (`@mcap/core`, `@mcap/support` from npm, installed on
//! demand outside the repository, skipped with a note where node or the registry are missing)
//! read the files; and `acquire --live` serves the loop over the Foxglove WebSocket protocol
//! (`foxglove.sdk.v1`, the current name of `foxglove.websocket.v1`) to a real WebSocket client on
//! loopback.

use rand::RngExt;
use serde_json::Value;
use std::collections::{BTreeMap, HashMap};
use std::io::{BufRead, BufReader, Read};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};
use usview::acquire::scene::{IMAGE_ID, IMAGE_MESH_BEAMS, IMAGE_MESH_RINGS};
use usview::anatomy::Priors;
use usview::logs::topics::{self, Encoding, MAX_SAFE_INTEGER};
use usview::mdp::EnvConfig;
use usview::rl::{self, AgentConfig, QAgent, QNetConfig, TrainedInfo};
use usview::sim::SectorGeometry;

mod common;
use common::usview;

// ---------------------------------------------------------------------------------------------
// The viewer's rules

/// The JSON-schema rules of the Foxglove viewer (`parseJsonSchema` of Foxglove Studio /
/// Lichtblick): an object declares `properties`; every property has one `type` among object,
/// array, string, number, integer, boolean (no type arrays, no `null`); an array has `items`
/// whose type is not an array; a string's `contentEncoding` is absent or base64; `oneOf` only with
/// numeric `const`s.
fn viewer_accepts_object(s: &Value, path: &str) -> Result<(), String> {
    if s["type"] != "object" {
        return Err(format!("{path}: expected \"type\": \"object\", got {}", s["type"]));
    }
    let props = s["properties"]
        .as_object()
        .ok_or_else(|| format!("{path}: object without properties (Cannot convert undefined or null to object)"))?;
    for (k, p) in props {
        viewer_accepts_field(p, &format!("{path}.{k}"))?;
    }
    Ok(())
}

fn viewer_accepts_field(p: &Value, path: &str) -> Result<(), String> {
    if let Some(alts) = p.get("oneOf") {
        let ok = alts
            .as_array()
            .is_some_and(|a| a.iter().all(|x| x["const"].is_number()));
        return if ok {
            Ok(())
        } else {
            Err(format!("{path}: oneOf alternatives must have number values"))
        };
    }
    match p["type"].as_str() {
        Some("boolean" | "number" | "integer") => Ok(()),
        Some("string") => match p.get("contentEncoding") {
            None => Ok(()),
            Some(e) if e == "base64" => Ok(()),
            Some(e) => Err(format!("{path}: unsupported contentEncoding {e}")),
        },
        Some("object") => viewer_accepts_object(p, path),
        Some("array") => {
            let items = &p["items"];
            match items["type"].as_str() {
                Some("boolean" | "number" | "integer") => Ok(()),
                Some("string") if items.get("contentEncoding").is_none() => Ok(()),
                Some("object") => viewer_accepts_object(items, &format!("{path}[]")),
                _ => Err(format!("{path}: unsupported type {} for array item", items["type"])),
            }
        }
        _ => Err(format!("{path}: unsupported type {}", p["type"])),
    }
}

/// `v` conforms to schema `s`: types, required fields, no undeclared fields, enums, string
/// patterns of our seeds, array lengths, integers within `[minimum, maximum]` and 2^53.
fn conforms(s: &Value, v: &Value, path: &str) -> Result<(), String> {
    let err = |what: String| Err(format!("{path}: {what} (value {v})"));
    match s["type"].as_str() {
        Some("object") => {
            let Some(o) = v.as_object() else {
                return err("not an object".into());
            };
            let props = s["properties"].as_object().expect("checked by viewer_accepts");
            for r in s["required"].as_array().into_iter().flatten() {
                let r = r.as_str().unwrap();
                if !o.contains_key(r) {
                    return err(format!("required {r} missing"));
                }
            }
            for (k, x) in o {
                match props.get(k) {
                    Some(ps) => conforms(ps, x, &format!("{path}.{k}"))?,
                    None => return err(format!("{k} is not a declared property")),
                }
            }
            Ok(())
        }
        Some("array") => {
            let Some(a) = v.as_array() else {
                return err("not an array".into());
            };
            if let Some(n) = s["minItems"].as_u64() {
                if (a.len() as u64) < n {
                    return err(format!("fewer than {n} items"));
                }
            }
            if let Some(n) = s["maxItems"].as_u64() {
                if a.len() as u64 > n {
                    return err(format!("more than {n} items"));
                }
            }
            for (i, x) in a.iter().enumerate() {
                conforms(&s["items"], x, &format!("{path}[{i}]"))?;
            }
            Ok(())
        }
        Some("string") => {
            let Some(x) = v.as_str() else {
                return err("not a string".into());
            };
            if let Some(e) = s["enum"].as_array() {
                if !e.iter().any(|e| e == x) {
                    return err(format!("not one of {}", s["enum"]));
                }
            }
            match s["pattern"].as_str() {
                None => Ok(()),
                Some("^[0-9]{1,20}$") if x.parse::<u64>().is_ok() && x.bytes().all(|b| b.is_ascii_digit()) => Ok(()),
                Some(p) => err(format!("does not match {p}")),
            }
        }
        Some("number") => {
            if v.is_number() {
                Ok(())
            } else {
                err("not a number".into())
            }
        }
        Some("integer") => {
            let n = match (v.as_u64(), v.as_i64()) {
                (Some(u), _) => u as i128,
                (None, Some(i)) => i as i128,
                _ => return err("not an integer".into()),
            };
            if n.unsigned_abs() > MAX_SAFE_INTEGER as u128 {
                return err("beyond 2^53".into());
            }
            if s["minimum"].as_i64().is_some_and(|m| n < m as i128)
                || s["maximum"].as_u64().is_some_and(|m| n > m as i128)
            {
                return err("out of its range".into());
            }
            Ok(())
        }
        Some("boolean") => {
            if v.is_boolean() {
                Ok(())
            } else {
                err("not a boolean".into())
            }
        }
        t => err(format!("schema type {t:?}")),
    }
}

#[test]
fn the_validator_rejects_what_the_viewer_rejects() {
    let bad_schemas = [
        r#"{"type":"object"}"#,
        r#"{"type":"object","properties":{"a":{"type":"object"}}}"#,
        r#"{"type":"object","properties":{"a":{"type":["integer","null"]}}}"#,
        r#"{"type":"object","properties":{"a":{"type":"array"}}}"#,
        r#"{"type":"object","properties":{"a":{"type":"array","items":{"type":"array","items":{"type":"number"}}}}}"#,
        r#"{"type":"object","properties":{"a":{"description":"no type"}}}"#,
    ];
    for b in bad_schemas {
        assert!(
            viewer_accepts_object(&serde_json::from_str(b).unwrap(), "").is_err(),
            "{b}"
        );
    }
    let s: Value = serde_json::from_str(
        r#"{"type":"object","properties":{"n":{"type":"integer"},"s":{"type":"string","pattern":"^[0-9]{1,20}$"}},"required":["n"]}"#,
    )
    .unwrap();
    viewer_accepts_object(&s, "").unwrap();
    conforms(&s, &serde_json::json!({"n": 3, "s": "18446744073709551615"}), "").unwrap();
    for bad in [
        serde_json::json!({"s": "1"}),
        serde_json::json!({"n": null}),
        serde_json::json!({"n": 4193085485352532715u64}),
        serde_json::json!({"n": 1.5}),
        serde_json::json!({"n": 1, "s": 7}),
        serde_json::json!({"n": 1, "s": "-1"}),
        serde_json::json!({"n": 1, "other": true}),
    ] {
        assert!(conforms(&s, &bad, "").is_err(), "{bad}");
    }
}

// ---------------------------------------------------------------------------------------------
// The files

fn priors() -> Priors {
    Priors::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/priors-a4c.toml")).expect("shipped priors")
}

/// An untrained agent (fixed libtorch seed) saved with its config, as `train-rl` would.
fn tiny_agent(dir: &Path) -> PathBuf {
    let env = EnvConfig {
        image_size: 64,
        horizon: 6,
        ..Default::default()
    };
    let net = QNetConfig {
        hidden: vec![16],
        history: 1,
        ..Default::default()
    };
    let path = dir.join("agent.safetensors");
    usview::util::with_torch_seed(7, || {
        let agent = QAgent::new(rl::obs_dim(net.history), &net);
        let cfg = AgentConfig::new(&net, &env, &priors(), TrainedInfo::default());
        rl::save_agent(&agent, &cfg, &path).expect("save agent");
    });
    path
}

fn acquire_args(weights: &Path, out: &Path, episodes: usize) -> Vec<String> {
    let mut v: Vec<String> = [
        "acquire",
        "--robot-sim",
        "--perception",
        "labels",
        "--phantom-seeds",
        "106,107",
        "--spacing-mm",
        "2",
        "--image-size",
        "64",
        "--scene-cell-mm",
        "8",
        "--threads",
        "1",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    v.extend(["--episodes".into(), episodes.to_string()]);
    v.extend(["--weights".into(), weights.display().to_string()]);
    v.extend(["--out".into(), out.display().to_string()]);
    v
}

fn run_ok(cmd: &mut Command, what: &str) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("{what}: {e}"));
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{what} failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

struct Fixtures {
    run: PathBuf,
    dataset: PathBuf,
    episodes: usize,
}

/// A 2-episode `acquire` run log and an 8-sample `simulate` dataset (special cases on), made once.
fn fixtures() -> &'static Fixtures {
    static F: OnceLock<Fixtures> = OnceLock::new();
    F.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("foxglove-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let weights = tiny_agent(&dir);
        let run = dir.join("run.mcap");
        run_ok(usview().args(acquire_args(&weights, &run, 2)), "acquire");
        let dataset = dir.join("dataset.mcap");
        run_ok(
            usview()
                .args([
                    "simulate",
                    "--phantom-seeds",
                    "3",
                    "--views",
                    "near-a4c",
                    "--count",
                    "8",
                    "--size",
                    "64",
                    "--spacing-mm",
                    "2",
                    "--special-case",
                    "--seed",
                    "5",
                    "--out",
                ])
                .arg(&dataset),
            "simulate",
        );
        Fixtures {
            run,
            dataset,
            episodes: 2,
        }
    })
}

/// Every message of a file, decoded by the `mcap` crate (CRCs checked).
struct Msg {
    topic: String,
    schema_name: String,
    schema: Vec<u8>,
    encoding: String,
    sequence: u32,
    log_time: u64,
    data: Vec<u8>,
}

fn messages(path: &Path) -> Vec<Msg> {
    let bytes = std::fs::read(path).unwrap();
    mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| {
            let m = m.unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let s = m.channel.schema.as_ref().expect("every channel has a schema");
            Msg {
                topic: m.channel.topic.clone(),
                schema_name: s.name.clone(),
                schema: s.data.to_vec(),
                encoding: m.channel.message_encoding.clone(),
                sequence: m.sequence,
                log_time: m.log_time,
                data: m.data.to_vec(),
            }
        })
        .collect()
}

fn ts_ns(t: &Option<foxglove::messages::Timestamp>) -> Option<u64> {
    t.map(|t| u64::from(t.sec()) * 1_000_000_000 + u64::from(t.nsec()))
}

/// What [`check_file`] found, for the file-specific assertions.
#[derive(Default)]
struct Seen {
    counts: BTreeMap<String, usize>,
    json: Vec<(String, u32, Value)>,
    images: HashMap<u32, foxglove::messages::RawImage>,
    labels: HashMap<u32, foxglove::messages::RawImage>,
    labels_rgb: HashMap<u32, foxglove::messages::RawImage>,
    scenes: Vec<(u32, foxglove::messages::SceneUpdate)>,
}

/// The viewer's rules on every schema and message of `path`, and `timestamp == log_time` on
/// every Foxglove message.
fn check_file(path: &Path) -> Seen {
    use foxglove::messages::*;
    use foxglove::Decode;
    let mut seen = Seen::default();
    let mut schemas: HashMap<String, Value> = HashMap::new();
    for m in messages(path) {
        *seen.counts.entry(m.topic.clone()).or_default() += 1;
        let spec = topics::spec(&m.topic).unwrap_or_else(|| panic!("{} is not in the topic table", m.topic));
        let at = format!("{} {} frame {}", path.display(), m.topic, m.sequence);
        match spec.encoding {
            Encoding::Json { schema_name, schema } => {
                assert_eq!(m.encoding, "json", "{at}");
                assert_eq!(m.schema_name, schema_name, "{at}");
                assert_eq!(m.schema, schema.as_bytes(), "{at}: the file carries the table's schema");
                let s = schemas.entry(m.topic.clone()).or_insert_with(|| {
                    let s: Value = serde_json::from_slice(&m.schema).unwrap();
                    viewer_accepts_object(&s, &m.topic).unwrap_or_else(|e| panic!("the viewer rejects {e}"));
                    s
                });
                let v: Value = serde_json::from_slice(&m.data).unwrap_or_else(|e| panic!("{at}: {e}"));
                conforms(s, &v, &m.topic).unwrap_or_else(|e| panic!("{at}: {e}"));
                seen.json.push((m.topic.clone(), m.sequence, v));
            }
            Encoding::Protobuf(name) => {
                assert_eq!(
                    (m.encoding.as_str(), m.schema_name.as_str()),
                    ("protobuf", name),
                    "{at}"
                );
                let t = Some(m.log_time);
                let d = &m.data[..];
                match name {
                    "foxglove.RawImage" => {
                        let img = RawImage::decode(d).unwrap();
                        assert_eq!(ts_ns(&img.timestamp), t, "{at}");
                        assert_eq!(img.data.len(), (img.step * img.height) as usize, "{at}");
                        let slot = match m.topic.as_str() {
                            topics::US_IMAGE => &mut seen.images,
                            topics::US_LABELS => &mut seen.labels,
                            _ => &mut seen.labels_rgb,
                        };
                        slot.insert(m.sequence, img);
                    }
                    "foxglove.ImageAnnotations" => {
                        let a = ImageAnnotations::decode(d).unwrap();
                        assert_eq!(ts_ns(&a.timestamp), t, "{at}");
                        assert!(a.points.iter().all(|p| ts_ns(&p.timestamp) == t), "{at}");
                    }
                    "foxglove.FrameTransform" => {
                        assert_eq!(ts_ns(&FrameTransform::decode(d).unwrap().timestamp), t, "{at}")
                    }
                    "foxglove.PoseInFrame" => assert_eq!(ts_ns(&PoseInFrame::decode(d).unwrap().timestamp), t, "{at}"),
                    "foxglove.Log" => assert_eq!(ts_ns(&Log::decode(d).unwrap().timestamp), t, "{at}"),
                    "foxglove.SceneUpdate" => {
                        let s = SceneUpdate::decode(d).unwrap();
                        for e in &s.entities {
                            assert_eq!(ts_ns(&e.timestamp), t, "{at}: entity {}", e.id);
                        }
                        for x in &s.deletions {
                            assert_eq!(ts_ns(&x.timestamp), t, "{at}: deletion");
                        }
                        seen.scenes.push((m.sequence, s));
                    }
                    other => panic!("{at}: no check for {other}"),
                }
            }
        }
    }
    // the colour overlay is the class map in the annotation colours, pixel for pixel
    assert_eq!(seen.labels_rgb.len(), seen.labels.len(), "{}", path.display());
    for (seq, rgb) in &seen.labels_rgb {
        let l = &seen.labels[seq];
        assert_eq!(
            (rgb.encoding.as_str(), rgb.width, rgb.height, rgb.step),
            ("rgb8", l.width, l.height, 3 * l.width)
        );
        for (c, px) in l.data.iter().zip(rgb.data.chunks(3)) {
            assert_eq!(px, usview::logs::class_rgb8(*c), "frame {seq} class {c}");
        }
    }
    assert!(
        seen.labels.values().any(|l| l.data.iter().any(|&c| c > 0)),
        "some classes in view"
    );
    seen
}

fn json_of<'a>(seen: &'a Seen, topic: &str) -> Vec<&'a Value> {
    seen.json
        .iter()
        .filter(|(t, _, _)| t == topic)
        .map(|(_, _, v)| v)
        .collect()
}

/// The render seed of episode `i` of an `acquire --seed 0` run, as acquire draws it.
fn episode_render_seed(i: usize) -> u64 {
    usview::util::rng(0, (2 << 40) + i as u64).random()
}

/// A beating-heart run and dataset (`--heart-rate`) pass the same rules; their frames carry the
/// cardiac phase and their episodes the simulated time.
#[test]
fn beating_heart_logs_pass_the_viewer_rules() {
    let dir = tempfile::tempdir().unwrap();
    let weights = tiny_agent(dir.path());
    let run = dir.path().join("beating.mcap");
    let mut args = acquire_args(&weights, &run, 1);
    args.extend(["--heart-rate", "90", "--gate", "none", "--start-mix", "spec"].map(String::from));
    run_ok(usview().args(args), "acquire --heart-rate");
    let seen = check_file(&run);
    let phases: Vec<f64> = json_of(&seen, topics::ANATOMY_FEATURES)
        .iter()
        .map(|f| f["cardiac_phase"].as_f64().expect("a phase on every frame"))
        .collect();
    assert!(phases.len() >= 2 && phases.iter().all(|p| (0.0..1.0).contains(p)));
    assert!(phases.windows(2).any(|w| w[0] != w[1]), "the heart beats: {phases:?}");
    for s in json_of(&seen, topics::DATASET_SAMPLE) {
        assert!(s["cardiac_phase"].is_number());
    }
    for e in json_of(&seen, topics::EPISODE) {
        assert!(e["sim_time_s"].as_f64().unwrap() > 0.0);
    }
    let dataset = dir.path().join("beating-dataset.mcap");
    run_ok(
        usview()
            .args([
                "simulate",
                "--phantom-seeds",
                "3",
                "--views",
                "near-a4c",
                "--count",
                "4",
                "--size",
                "64",
                "--spacing-mm",
                "2",
                "--heart-rate",
                "72",
                "--out",
            ])
            .arg(&dataset),
        "simulate --heart-rate",
    );
    let seen = check_file(&dataset);
    assert_eq!(json_of(&seen, topics::DATASET_SAMPLE).len(), 4);
}

#[test]
fn every_message_of_a_run_and_a_dataset_passes_the_viewer_rules() {
    let f = fixtures();

    // --- the acquire run
    let seen = check_file(&f.run);
    let frames = seen.images.len();
    assert!(frames >= 2 * f.episodes, "{frames} frames");
    for t in [
        topics::US_LABELS,
        topics::US_LABELS_RGB,
        topics::SEG_ANNOTATIONS,
        topics::ANATOMY_FEATURES,
        topics::RL_STEP,
        topics::PROBE_POSE,
        topics::SCENE,
        topics::DATASET_SAMPLE,
    ] {
        assert_eq!(seen.counts.get(t), Some(&frames), "{t}");
    }
    assert_eq!(seen.counts.get(topics::EPISODE), Some(&f.episodes));
    // seeds above 2^53 travel exactly, as strings
    let expected: Vec<u64> = (0..f.episodes).map(episode_render_seed).collect();
    assert!(
        expected.iter().any(|&s| s > 1 << 53),
        "{expected:?}: a seed above 2^53 is tested"
    );
    for e in json_of(&seen, topics::EPISODE) {
        let i = e["episode"].as_u64().unwrap() as usize;
        assert_eq!(e["render_seed"], Value::String(expected[i].to_string()));
        assert_eq!(e["phantom_seed"], Value::String(["106", "107"][i].into()));
    }
    for s in json_of(&seen, topics::DATASET_SAMPLE) {
        let i = s["source"]["episode"].as_u64().unwrap() as usize;
        assert_eq!(s["render_seed"], Value::String(expected[i].to_string()));
        assert!(s["artifacts"].is_object(), "{s}");
    }
    // absent, not null: the stop frame has no action
    let steps = json_of(&seen, topics::RL_STEP);
    assert_eq!(steps.iter().filter(|s| s.get("action").is_none()).count(), f.episodes);
    assert!(steps
        .iter()
        .all(|s| s.get("stop").is_some() == s.get("action").is_none()));
    // and the readers of usview read the strings back as the same numbers
    let log = usview::acquire::replay::scan_run(&f.run, |_| Ok(())).unwrap();
    assert_eq!(log.episodes.iter().map(|e| e.render_seed).collect::<Vec<_>>(), expected);
    let (_, ds) = usview::logs::read_frames(&f.run).unwrap();
    assert_eq!(ds.len(), frames);
    assert!(ds
        .iter()
        .all(|d| expected.contains(&d.sample.as_ref().unwrap().render_seed)));

    // the scene: heart, reference plane and probe at each episode start, the image every frame
    let starts: Vec<_> = seen.scenes.iter().filter(|(_, s)| !s.deletions.is_empty()).collect();
    assert_eq!(starts.len(), f.episodes);
    for (_, s) in &starts {
        let ids: Vec<&str> = s.entities.iter().map(|e| e.id.as_str()).collect();
        assert_eq!(ids, ["heart", "reference-a4c", "probe", IMAGE_ID]);
    }
    let g = SectorGeometry::with_size(64, 64);
    let inside: Vec<usize> = (0..64 * 64).filter(|&p| g.inside_pixel(p / 64, p % 64)).collect();
    for (seq, s) in &seen.scenes {
        let e = s
            .entities
            .iter()
            .find(|e| e.id == IMAGE_ID)
            .expect("the image in every /scene");
        assert_eq!((e.frame_id.as_str(), e.frame_locked), ("probe", true));
        let t = &e.triangles[0];
        assert_eq!(t.points.len(), 1 + IMAGE_MESH_RINGS * IMAGE_MESH_BEAMS);
        assert_eq!(t.colors.len(), t.points.len());
        // its greys are the frame's: the mean over the mesh (vertices weighted by their share of
        // the sector's area, i.e. by their radius) follows the mean over the sector's pixels
        let img = &seen.images[seq].data;
        let mean_img = inside.iter().map(|&p| img[p] as f64).sum::<f64>() / (255.0 * inside.len() as f64);
        let w: Vec<f64> = t.points.iter().map(|p| (p.x * p.x + p.z * p.z).sqrt()).collect();
        let mean_mesh = t.colors.iter().zip(&w).map(|(c, w)| c.r * w).sum::<f64>() / w.iter().sum::<f64>();
        assert!(
            (mean_img - mean_mesh).abs() < 0.05,
            "frame {seq}: image {mean_img:.3}, mesh {mean_mesh:.3}"
        );
    }

    // --- the simulate dataset
    let seen = check_file(&f.dataset);
    assert_eq!(seen.images.len(), 8);
    assert_eq!(seen.counts.get(topics::DATASET_SAMPLE), Some(&8));
    let (_, ds) = usview::logs::read_frames(&f.dataset).unwrap();
    let samples = json_of(&seen, topics::DATASET_SAMPLE);
    for (d, s) in ds.iter().zip(&samples) {
        let rec = d.sample.as_ref().unwrap();
        assert_eq!(s["render_seed"], Value::String(rec.render_seed.to_string()));
        assert_eq!(s["phantom_seed"], "3");
        assert!(s.get("source").is_none());
        assert!(!d.artifact_tags().is_empty(), "special cases: artifacts on every frame");
    }
    assert!(ds.iter().any(|d| d.sample.as_ref().unwrap().render_seed > 1 << 53));
}

// ---------------------------------------------------------------------------------------------
// Foxglove's JavaScript readers

/// `node_modules` with `@mcap/core` and `@mcap/support`, installed on first use into
/// `$USVIEW_NODE_CACHE` (default `~/.cache/usview/node`); `None` (with a note) where node, npm or
/// the registry are not available.
fn node_modules() -> Option<PathBuf> {
    const PKGS: [&str; 2] = ["@mcap/core@2.2.2", "@mcap/support@1.1.0"];
    let have = |c: &str| {
        Command::new(c)
            .arg("--version")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    };
    if !have("node") {
        println!("note: node is not on PATH: skipping the @mcap/core reader");
        return None;
    }
    let dir = std::env::var_os("USVIEW_NODE_CACHE")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| Path::new(&h).join(".cache/usview/node")))?;
    let nm = dir.join("node_modules");
    if nm.join("@mcap/core/package.json").exists() && nm.join("@mcap/support/package.json").exists() {
        return Some(nm);
    }
    if !have("npm") {
        println!("note: npm is not on PATH: skipping the @mcap/core reader");
        return None;
    }
    std::fs::create_dir_all(&dir).ok()?;
    let pkg = dir.join("package.json");
    if !pkg.exists() {
        std::fs::write(&pkg, r#"{"name":"usview-node-readers","private":true}"#).ok()?;
    }
    println!("note: installing {} into {}", PKGS.join(" "), dir.display());
    let out = Command::new("npm")
        .args(["install", "--no-audit", "--no-fund", "--prefix"])
        .arg(&dir)
        .args(PKGS)
        .output();
    match out {
        Ok(o) if o.status.success() && nm.join("@mcap/support/package.json").exists() => Some(nm),
        Ok(o) => {
            let err = String::from_utf8_lossy(&o.stderr);
            println!(
                "note: npm install failed (no registry?): skipping the @mcap/core reader: {}",
                err.lines().last().unwrap_or("")
            );
            None
        }
        Err(e) => {
            println!("note: npm did not run ({e}): skipping the @mcap/core reader");
            None
        }
    }
}

#[test]
fn foxglove_js_readers_decode_the_files() {
    let Some(nm) = node_modules() else { return };
    let f = fixtures();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/read_mcap_node.cjs");
    for (path, episodes) in [(&f.run, f.episodes), (&f.dataset, 0)] {
        let out = Command::new("node").arg(&script).arg(&nm).arg(path).output().unwrap();
        assert!(
            out.status.success(),
            "read_mcap_node.cjs {}:\n{}",
            path.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        let v: Value = serde_json::from_slice(&out.stdout).expect("JSON from read_mcap_node.cjs");
        let mut counts: BTreeMap<String, u64> = BTreeMap::new();
        for m in messages(path) {
            *counts.entry(m.topic).or_default() += 1;
        }
        let total: u64 = counts.values().sum();
        let as_map = |x: &Value| -> BTreeMap<String, u64> {
            x.as_object()
                .unwrap()
                .iter()
                .map(|(k, n)| (k.clone(), n.as_u64().unwrap()))
                .collect()
        };
        assert_eq!(as_map(&v["counts"]), counts, "stream reader");
        assert_eq!(as_map(&v["indexed_counts"]), counts, "indexed reader");
        assert_eq!(as_map(&v["statistics_counts"]), counts, "statistics");
        assert_eq!(v["statistics_message_count"].as_u64(), Some(total));
        assert_eq!(v["decoded"].as_u64(), Some(total), "{}", v["decode_errors"]);
        assert_eq!(v["decode_errors"], serde_json::json!([]));
        assert_eq!(v["timestamp_mismatches"], serde_json::json!([]));
        assert_eq!(v["unsafe_integer_messages"], 0);
        assert_eq!(v["labels_rgb_encodings"], serde_json::json!(["rgb8"]));
        for t in v["seed_types"].as_array().unwrap() {
            assert!(t.as_str().unwrap().ends_with(":string"), "{t}");
        }
        for (t, [name, enc, msg]) in [
            (topics::US_LABELS_RGB, ["foxglove.RawImage", "protobuf", "protobuf"]),
            (topics::DATASET_SAMPLE, ["usview.DatasetSample", "jsonschema", "json"]),
        ] {
            assert_eq!(v["schemas"][t], serde_json::json!([name, enc, msg]), "{t}");
        }
        if episodes > 0 {
            // JavaScript reads the seeds with every digit
            let expected: Vec<Value> = (0..episodes)
                .map(|i| Value::String(episode_render_seed(i).to_string()))
                .collect();
            assert_eq!(v["seeds"]["episode_render_seed"], Value::Array(expected));
            assert_eq!(v["scene_entities"]["heart"], episodes);
            assert_eq!(
                v["scene_entities"][IMAGE_ID].as_u64(),
                counts.get(topics::SCENE).copied()
            );
        }
    }
    // the readers do check: a damaged chunk is reported
    let mut bytes = std::fs::read(&f.run).unwrap();
    let footer = bytes.len() - 8 - 20;
    let summary_start = u64::from_le_bytes(bytes[footer..footer + 8].try_into().unwrap()) as usize;
    for b in &mut bytes[summary_start / 2..summary_start / 2 + 64] {
        *b ^= 0x5a;
    }
    let bad = std::env::temp_dir().join(format!("usview-damaged-{}.mcap", std::process::id()));
    std::fs::write(&bad, &bytes).unwrap();
    let out = Command::new("node").arg(&script).arg(&nm).arg(&bad).output().unwrap();
    let _ = std::fs::remove_file(&bad);
    let reported = !out.status.success()
        || serde_json::from_slice::<Value>(&out.stdout)
            .is_ok_and(|v| !v["decode_errors"].as_array().unwrap().is_empty());
    assert!(reported, "a damaged file passed the JS readers");
}

// ---------------------------------------------------------------------------------------------
// Live

type Ws = tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>;

/// The Foxglove WebSocket protocol v1 under the name the `foxglove` crate's server (0.30)
/// negotiates: `foxglove.sdk.v1`, the renamed `foxglove.websocket.v1` (same messages; the server
/// answers 400 to a client that offers only the old name).
const SUBPROTOCOL: &str = "foxglove.sdk.v1";

fn connect(url: &str) -> Ws {
    use tungstenite::client::IntoClientRequest;
    let mut req = url.into_client_request().unwrap();
    req.headers_mut()
        .insert("Sec-WebSocket-Protocol", SUBPROTOCOL.parse().unwrap());
    let (ws, resp) = tungstenite::connect(req).unwrap_or_else(|e| panic!("connecting to {url}: {e}"));
    assert_eq!(
        resp.headers()
            .get("Sec-WebSocket-Protocol")
            .map(|h| h.to_str().unwrap()),
        Some(SUBPROTOCOL)
    );
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_ref() {
        s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    }
    ws
}

/// Read until the server advertised every topic of the table: `channel id -> (topic, schema)`.
fn advertised(ws: &mut Ws) -> HashMap<u64, (String, Value)> {
    let mut channels = HashMap::new();
    let mut server_info = false;
    while channels.len() < topics::TOPICS.len() {
        let m = ws.read();
        if std::env::var_os("USVIEW_WS_DEBUG").is_some() {
            eprintln!("ws: {m:?}");
        }
        match m.expect("advertise") {
            tungstenite::Message::Text(t) => {
                let v: Value = serde_json::from_str(&t).unwrap();
                match v["op"].as_str() {
                    Some("serverInfo") => server_info = true,
                    Some("advertise") => {
                        for c in v["channels"].as_array().unwrap() {
                            channels.insert(
                                c["id"].as_u64().unwrap(),
                                (c["topic"].as_str().unwrap().to_string(), c.clone()),
                            );
                        }
                    }
                    _ => {}
                }
            }
            _ => continue,
        }
    }
    assert!(server_info, "serverInfo comes first");
    channels
}

fn subscribe_all(ws: &mut Ws, channels: &HashMap<u64, (String, Value)>) {
    let subs: Vec<Value> = channels
        .keys()
        .map(|&id| serde_json::json!({"id": id, "channelId": id}))
        .collect();
    let msg = serde_json::json!({"op": "subscribe", "subscriptions": subs});
    ws.send(tungstenite::Message::Text(msg.to_string().into())).unwrap();
}

/// Collect a child's stdout on a thread; the first line with `ws://` is sent back.
fn stdout_reader(child: &mut Child) -> (std::sync::mpsc::Receiver<String>, std::thread::JoinHandle<String>) {
    let (tx, rx) = std::sync::mpsc::channel();
    let out = child.stdout.take().unwrap();
    let h = std::thread::spawn(move || {
        let mut all = String::new();
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            if let Some(i) = line.find("ws://") {
                let url: String = line[i..].split_whitespace().next().unwrap().to_string();
                let _ = tx.send(url);
            }
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    (rx, h)
}

#[test]
fn acquire_live_serves_the_loop_over_foxglove_websocket() {
    use foxglove::Decode;
    let dir = tempfile::tempdir().unwrap();
    let weights = tiny_agent(dir.path());
    let run = dir.path().join("live.mcap");
    let episodes = 4;
    let mut child = usview()
        .args(acquire_args(&weights, &run, episodes))
        .args(["--latency-ms", "150", "--live", "127.0.0.1:0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (urls, stdout) = stdout_reader(&mut child);
    let url = urls
        .recv_timeout(Duration::from_secs(120))
        .expect("acquire prints its ws:// address");
    let mut ws = connect(&url);
    let channels = advertised(&mut ws);
    let mut by_topic: HashMap<&str, &Value> = HashMap::new();
    for (topic, c) in channels.values() {
        let spec = topics::spec(topic).unwrap_or_else(|| panic!("advertised {topic} is not in the table"));
        by_topic.insert(spec.topic, c);
        match spec.encoding {
            Encoding::Json { schema_name, schema } => {
                assert_eq!(
                    (c["encoding"].as_str(), c["schemaName"].as_str()),
                    (Some("json"), Some(schema_name))
                );
                assert_eq!(c["schemaEncoding"], "jsonschema");
                assert_eq!(c["schema"], schema);
                viewer_accepts_object(&serde_json::from_str(schema).unwrap(), topic).unwrap();
            }
            Encoding::Protobuf(name) => {
                assert_eq!(
                    (c["encoding"].as_str(), c["schemaName"].as_str()),
                    (Some("protobuf"), Some(name))
                );
                assert_eq!(c["schemaEncoding"], "protobuf");
            }
        }
    }
    assert_eq!(by_topic.len(), topics::TOPICS.len());
    subscribe_all(&mut ws, &channels);

    // a second client that subscribes to everything and never reads
    let mut idle = connect(&url);
    let idle_channels = advertised(&mut idle);
    subscribe_all(&mut idle, &idle_channels);

    let schemas: HashMap<&str, Value> = topics::TOPICS
        .iter()
        .filter_map(|t| match t.encoding {
            Encoding::Json { schema, .. } => Some((t.topic, serde_json::from_str(schema).unwrap())),
            _ => None,
        })
        .collect();
    let mut got: BTreeMap<String, usize> = BTreeMap::new();
    let mut heart = false;
    let mut image_in_scene = false;
    let want = [
        topics::US_IMAGE,
        topics::US_LABELS,
        topics::US_LABELS_RGB,
        topics::SEG_ANNOTATIONS,
        topics::ANATOMY_FEATURES,
        topics::RL_STEP,
        topics::TF,
        topics::PROBE_POSE,
        topics::SCENE,
        topics::DATASET_SAMPLE,
    ];
    let deadline = Instant::now() + Duration::from_secs(60);
    while !(want.iter().all(|t| got.contains_key(*t)) && heart && image_in_scene) {
        assert!(
            Instant::now() < deadline,
            "live messages so far: {got:?}, heart {heart}"
        );
        let msg = match ws.read() {
            Ok(m) => m,
            Err(e) => panic!("live read: {e}; so far {got:?}, heart {heart}, image {image_in_scene}"),
        };
        let tungstenite::Message::Binary(b) = msg else { continue };
        assert_eq!(b[0], 0x01, "MessageData opcode");
        let sub = u32::from_le_bytes(b[1..5].try_into().unwrap()) as u64;
        let log_time = u64::from_le_bytes(b[5..13].try_into().unwrap());
        let payload = &b[13..];
        let topic = channels[&sub].0.as_str();
        *got.entry(topic.to_string()).or_default() += 1;
        match topic {
            topics::US_IMAGE | topics::US_LABELS_RGB => {
                let img = foxglove::messages::RawImage::decode(payload).unwrap();
                assert_eq!(ts_ns(&img.timestamp), Some(log_time));
                assert_eq!((img.width, img.height), (64, 64));
            }
            topics::SCENE => {
                let s = foxglove::messages::SceneUpdate::decode(payload).unwrap();
                for e in &s.entities {
                    assert_eq!(ts_ns(&e.timestamp), Some(log_time));
                    heart |= e.id == "heart";
                    image_in_scene |= e.id == IMAGE_ID && e.triangles[0].colors.len() == e.triangles[0].points.len();
                }
            }
            t if schemas.contains_key(t) => {
                let v: Value = serde_json::from_slice(payload).unwrap();
                conforms(&schemas[t], &v, t).unwrap();
            }
            _ => {}
        }
    }
    // the client goes away without a close frame; the loop does not stall
    drop(ws);
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(120) {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "acquire --live stalled after its client left:\n{}",
                stdout.join().unwrap()
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let mut stderr = String::new();
    child.stderr.take().unwrap().read_to_string(&mut stderr).unwrap();
    let stdout = stdout.join().unwrap();
    assert!(status.success(), "acquire --live failed:\n{stdout}\n{stderr}");
    assert!(stdout.contains("overall"), "{stdout}");
    drop(idle);
    // the MCAP is whole
    let (_, frames) = usview::logs::read_frames(&run).unwrap();
    assert!(frames.len() >= 2 * episodes, "{} frames", frames.len());
    let log = usview::acquire::replay::scan_run(&run, |_| Ok(())).unwrap();
    assert_eq!(log.episodes.len(), episodes);
}

#[test]
fn acquire_live_on_a_port_in_use_fails_in_one_line() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("absent.safetensors");
    let run = dir.path().join("never.mcap");
    let out = usview()
        .args(acquire_args(&weights, &run, 1))
        .args(["--live", &format!("127.0.0.1:{port}")])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert_eq!(stderr.trim_end().lines().count(), 1, "one line:\n{stderr}");
    assert!(
        stderr.contains("--live") && stderr.contains("cannot listen") && stderr.contains(&port.to_string()),
        "{stderr}"
    );
    assert!(!run.exists());
    let out = usview()
        .args(acquire_args(&weights, &run, 1))
        .args(["--live", "127.0.0.1:http"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.trim_end().lines().count() == 1,
        "{stderr}"
    );
    assert!(stderr.contains("bad port"), "{stderr}");
}

/// Cost of the image in `/scene` per frame, as the writer thread pays it: `ImageMesh::entity` and
/// writing the scene (protobuf encoding, zstd) with and without it, on rendered 256 x 256 frames.
/// `cargo test --release --test foxglove -- --ignored image_mesh_cost --nocapture`
#[test]
#[ignore = "a measurement: prints the per-frame cost"]
fn image_mesh_cost_per_frame() {
    use usview::acquire::scene::{frame_scene, ImageMesh};
    use usview::logs::{LogWriter, Stamp, UsviewMetadata};
    use usview::sim::{ProbePose, RenderConfig, Renderer};
    let g = SectorGeometry::with_size(256, 256);
    let pc = usview::volume::phantom::PhantomConfig {
        spacing_mm: 2.0,
        ..Default::default()
    };
    let vol = usview::volume::phantom::generate(106, &pc);
    let reference = usview::volume::reference::reference_a4c(&vol, &Default::default()).unwrap();
    let mut r = Renderer::new(g, RenderConfig::default()).unwrap();
    // distinct frames (a repeated message would compress to nothing)
    let frames: Vec<Vec<u8>> = (0..96)
        .map(|i| {
            let mut iso = reference.pose.world_from_probe;
            iso.rotation *= nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.01 * i as f64, 0.0);
            let mut img = vec![0u8; 256 * 256];
            r.render_with_artifacts(&vol, &ProbePose::new(iso), i, &mut img);
            img
        })
        .collect();
    let t = Instant::now();
    let mesh = ImageMesh::new(&g);
    let build_ms = t.elapsed().as_secs_f64() * 1e3;
    let dir = tempfile::tempdir().unwrap();
    let run = |with_image: bool| -> (f64, f64, u64) {
        let path = dir.path().join(format!("scene-{with_image}.mcap"));
        let mut w = LogWriter::create(&path, &UsviewMetadata::new("test", g, serde_json::json!({}))).unwrap();
        let (mut entity_s, t0) = (0.0, Instant::now());
        let n = frames.len();
        for k in 0..n {
            let st = Stamp::periodic(k as u32, 50_000_000);
            let mut s = frame_scene(st.log_time_ns);
            if with_image {
                let te = Instant::now();
                s.entities.push(mesh.entity(&frames[k % frames.len()], st.log_time_ns));
                entity_s += te.elapsed().as_secs_f64();
            }
            w.write_proto(topics::SCENE, st, &s).unwrap();
        }
        w.finish().unwrap();
        let total_ms = t0.elapsed().as_secs_f64() * 1e3 / n as f64;
        (
            1e3 * entity_s / n as f64,
            total_ms,
            std::fs::metadata(&path).unwrap().len() / n as u64,
        )
    };
    let (_, plain_ms, plain_b) = run(false);
    let (entity_ms, image_ms, image_b) = run(true);
    // and /us/labels_rgb beside /us/labels, on the label slices of the same poses
    let slicer = usview::sim::Slicer::new(g);
    let labels: Vec<Vec<u8>> = (0..frames.len())
        .map(|i| {
            let mut iso = reference.pose.world_from_probe;
            iso.rotation *= nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.01 * i as f64, 0.0);
            let mut m = vec![0u8; 256 * 256];
            slicer.slice_into(&vol, &ProbePose::new(iso), &mut m);
            usview::anatomy::to_class_map(&mut m);
            m
        })
        .collect();
    let rgb = |with_rgb: bool| -> (f64, u64) {
        let path = dir.path().join(format!("labels-{with_rgb}.mcap"));
        let mut w = LogWriter::create(&path, &UsviewMetadata::new("test", g, serde_json::json!({}))).unwrap();
        let (n, t0) = (labels.len(), Instant::now());
        for k in 0..n {
            let st = Stamp::periodic(k as u32, 50_000_000);
            let l = &labels[k % labels.len()];
            w.write_mono8(topics::US_LABELS, st, 256, 256, l).unwrap();
            if with_rgb {
                let img = usview::logs::label_rgb_image(st.log_time_ns, 256, 256, l);
                w.write_proto(topics::US_LABELS_RGB, st, &img).unwrap();
            }
        }
        w.finish().unwrap();
        (
            t0.elapsed().as_secs_f64() * 1e3 / n as f64,
            std::fs::metadata(&path).unwrap().len() / n as u64,
        )
    };
    let (labels_ms, labels_b) = rgb(false);
    let (rgb_ms, rgb_b) = rgb(true);
    println!(
        "labels: /us/labels alone {labels_ms:.3} ms and {labels_b} bytes per frame, with /us/labels_rgb \
         {rgb_ms:.3} ms and {rgb_b} bytes"
    );
    let raw = mesh.entity(&frames[0], 0);
    let enc = foxglove::Encode::encoded_len(&foxglove::messages::SceneUpdate {
        deletions: vec![],
        entities: vec![raw],
    });
    println!(
        "image mesh: {} vertices, {} triangles; geometry built once in {build_ms:.2} ms; per frame: entity \
         (pixel averages + copies) {entity_ms:.3} ms, /scene written (encode + zstd) {plain_ms:.3} ms without the \
         image, {image_ms:.3} ms with it; {enc:?} bytes encoded, {plain_b} -> {image_b} bytes per frame in the file",
        mesh.vertices(),
        mesh.triangles()
    );
}
