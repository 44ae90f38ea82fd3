//! Segmentation metrics and post-processing at the crate boundary: `ap_per_class` and the greedy
//! matching against a NumPy reimplementation of Ultralytics' (`tests/data/ap_reference.py`) on
//! seeded random inputs (stored fixture, and fresh inputs when `$USVIEW_PYTHON` is set), to 1e-9;
//! and predicted class maps feeding the anatomy features.
//!
//! Regenerate the fixture: `. scripts/env.sh && $USVIEW_PYTHON tests/data/ap_reference.py --fixture`.

use rand::{RngExt, SeedableRng};
use serde_json::{json, Value};
use std::path::Path;
use std::process::Command;
use tch::{Device, Kind, Tensor};
use usview::anatomy::{Entity, FeatureConfig, FeatureExtractor};
use usview::seg::{ap_per_class, class_map, match_predictions, NUM_IOU};
use usview::sim::SectorGeometry;

const TOL: f64 = 1e-9;

fn f64s(v: &Value) -> Vec<f64> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

fn i64s(v: &Value) -> Vec<i64> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_i64().expect("integer"))
        .collect()
}

/// Runs one case through our functions, in the reference's output format.
fn ours(case: &Value) -> Value {
    if case.get("iou").is_some() {
        let iou: Vec<f32> = f64s(&case["iou"]).iter().map(|&v| v as f32).collect();
        let correct = match_predictions(&i64s(&case["pred_cls"]), &i64s(&case["gt_cls"]), &iou);
        return json!({ "correct": correct });
    }
    let flat: Vec<i64> = case["tp"]
        .as_array()
        .expect("array")
        .iter()
        .flat_map(|row| {
            if row.is_array() {
                i64s(row)
            } else {
                vec![row.as_i64().expect("integer")]
            }
        })
        .collect();
    let tp: Vec<[bool; NUM_IOU]> = flat
        .chunks_exact(NUM_IOU)
        .map(|r| std::array::from_fn(|t| r[t] != 0))
        .collect();
    let res = ap_per_class(
        &tp,
        &f64s(&case["conf"]),
        &i64s(&case["pred_cls"]),
        &i64s(&case["target_cls"]),
    );
    json!({
        "classes": res.iter().map(|c| c.class_id).collect::<Vec<_>>(),
        "ap": res.iter().map(|c| c.ap.to_vec()).collect::<Vec<_>>(),
        "p": res.iter().map(|c| c.precision).collect::<Vec<_>>(),
        "r": res.iter().map(|c| c.recall).collect::<Vec<_>>(),
        "f1": res.iter().map(|c| c.f1).collect::<Vec<_>>(),
    })
}

/// Largest absolute difference between two JSON values of the same structure (booleans and
/// integers must be equal).
fn max_diff(a: &Value, b: &Value, path: &str) -> f64 {
    match (a, b) {
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{path}: lengths differ");
            x.iter()
                .zip(y)
                .enumerate()
                .map(|(i, (p, q))| max_diff(p, q, &format!("{path}[{i}]")))
                .fold(0.0, f64::max)
        }
        (Value::Object(x), Value::Object(_)) => x
            .keys()
            .map(|k| max_diff(&a[k], &b[k], &format!("{path}.{k}")))
            .fold(0.0, f64::max),
        (Value::Bool(x), Value::Bool(y)) => {
            assert_eq!(x, y, "{path}");
            0.0
        }
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().expect("number"), y.as_f64().expect("number"));
            (x - y).abs()
        }
        _ => panic!("{path}: {a} vs {b}"),
    }
}

fn check_cases(cases: &[Value], expected: &[Value]) {
    assert_eq!(cases.len(), expected.len());
    let mut worst = 0.0f64;
    for (k, (case, want)) in cases.iter().zip(expected).enumerate() {
        let got = ours(case);
        let d = max_diff(&got, want, &format!("case {k}"));
        assert!(d < TOL, "case {k}: max difference {d:e}");
        worst = worst.max(d);
    }
    eprintln!("{} cases, largest absolute difference {worst:e}", cases.len());
}

#[test]
fn ap_and_matching_match_the_numpy_reference_fixture() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/seg_loss/ap_cases.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    let stored: Vec<Value> = serde_json::from_str(&text).expect("fixture JSON");
    let cases: Vec<Value> = stored.iter().map(|c| c["input"].clone()).collect();
    let expected: Vec<Value> = stored.iter().map(|c| c["output"].clone()).collect();
    assert!(cases.iter().any(|c| c.get("iou").is_some()) && cases.iter().any(|c| c.get("tp").is_some()));
    check_cases(&cases, &expected);
}

/// Fresh random inputs from Rust through the Python reference.
#[test]
fn ap_and_matching_match_the_numpy_reference_live() {
    let Ok(python) = std::env::var("USVIEW_PYTHON") else {
        eprintln!("skipped: USVIEW_PYTHON is not set (`. scripts/env.sh` sets it)");
        return;
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut cases = Vec::new();
    for k in 0..10 {
        let n = rng.random_range(1..300usize);
        let nc = rng.random_range(1..5i64);
        let mut tp = Vec::with_capacity(n * NUM_IOU);
        let mut conf = Vec::with_capacity(n);
        for _ in 0..n {
            let q: f64 = rng.random();
            let levels = (0..NUM_IOU).take_while(|&t| q < 0.8 - 0.06 * t as f64).count();
            tp.extend((0..NUM_IOU).map(|t| i64::from(t < levels)));
            conf.push(rng.random::<f64>() * if levels > 0 { 1.0 } else { 0.7 });
        }
        let pred_cls: Vec<i64> = (0..n)
            .map(|_| rng.random_range(0..nc + i64::from(k % 2 == 0)))
            .collect();
        let target_cls: Vec<i64> = (0..rng.random_range(1..200)).map(|_| rng.random_range(0..nc)).collect();
        cases.push(json!({ "tp": tp, "conf": conf, "pred_cls": pred_cls, "target_cls": target_cls }));
    }
    for _ in 0..10 {
        let (m, n, nc) = (
            rng.random_range(1..10usize),
            rng.random_range(1..25usize),
            rng.random_range(1..4i64),
        );
        let iou: Vec<f32> = (0..m * n)
            .map(|_| {
                if rng.random::<f64>() < 0.5 {
                    rng.random_range(0.3..1.0f32)
                } else {
                    0.0
                }
            })
            .collect();
        let pred_cls: Vec<i64> = (0..n).map(|_| rng.random_range(0..nc)).collect();
        let gt_cls: Vec<i64> = (0..m).map(|_| rng.random_range(0..nc)).collect();
        cases.push(json!({ "iou": iou, "pred_cls": pred_cls, "gt_cls": gt_cls }));
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let input = dir.path().join("cases.json");
    std::fs::write(&input, serde_json::to_vec(&cases).expect("JSON")).expect("write cases");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/ap_reference.py");
    let out = Command::new(python)
        .arg(script)
        .arg(&input)
        .output()
        .expect("run ap_reference.py");
    assert!(
        out.status.success(),
        "ap_reference.py failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let expected: Vec<Value> = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
    check_cases(&cases, &expected);
}

/// Predicted instances → class map → anatomy features: the closed loop's path.
#[test]
fn predicted_class_map_feeds_the_feature_extractor() {
    let geom = SectorGeometry::with_size(64, 64);
    let extractor = FeatureExtractor::new(&geom, &FeatureConfig::default()).expect("valid geometry");
    // LV (class 1) right of the beam axis, RV (class 0) left of it, both below the apex
    let masks = Tensor::zeros([2, 64, 64], (Kind::Bool, Device::Cpu));
    let _ = masks.get(0).narrow(0, 20, 20).narrow(1, 36, 14).fill_(1);
    let _ = masks.get(1).narrow(0, 20, 20).narrow(1, 14, 14).fill_(1);
    let dets = Tensor::from_slice(&[36f32, 20., 50., 40., 0.9, 1., 14., 20., 28., 40., 0.8, 0.]).view([2, 6]);
    let map = class_map(&dets, &masks).expect("consistent shapes");
    let codes: Vec<u8> = Vec::try_from(map.view([-1])).expect("Uint8 map");
    let f = extractor.from_class_map(&codes).expect("map of the geometry's size");
    let (lv, rv) = (f.entity(Entity::LV), f.entity(Entity::RV));
    // 20 x 14 px each, less the pixels outside the imaging sector (mirror images of each other)
    assert_eq!(lv.area_px, rv.area_px);
    assert!((250..=280).contains(&lv.area_px), "{lv:?}");
    assert!(lv.visible && rv.visible);
    assert!(
        lv.theta_rad > 0.0 && rv.theta_rad < 0.0,
        "LV right (+), RV left (-): {lv:?} {rv:?}"
    );
}
