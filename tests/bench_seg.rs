//! `usview bench seg` end to end without the Ultralytics baseline: every variant of the model is
//! timed over the frames asked for (interleaved with the others) and recorded with its layout.
mod common;
use common::{root, s, usview};

#[test]
fn bench_seg_times_every_variant_and_records_it() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("seg.json");
    let out = usview()
        .current_dir(root())
        .args(["bench", "seg", "--repeats", "10", "--threads", "1", "--seg-weights"])
        .arg(root().join("weights/yolo11n-seg.safetensors"))
        .args(["--ultralytics-python", "/nonexistent/python", "--json", s(&json)])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "bench seg failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("interleaved in rounds of"), "{stdout}");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = v["seg"].as_array().expect("one row per model");
    assert_eq!(rows.len(), 1);
    let row = &rows[0];
    assert_eq!(row["frames"], 10);
    assert!(
        row["ultralytics_predict_ms"].is_null(),
        "no baseline without its environment"
    );
    let variants = row["usview"].as_object().unwrap();
    for name in ["exact", "fp32", "bf16"] {
        assert!(variants.contains_key(name), "{name} missing: {:?}", variants.keys());
    }
    for (name, r) in variants {
        let ms = r["ms"].as_f64().unwrap();
        assert!(ms > 0.0 && ms.is_finite(), "{name}: {ms} ms");
        assert!(!r["layout"].as_str().unwrap().is_empty(), "{name}: a layout");
        assert!(r["ratio_to_ultralytics"].is_null());
        assert!(r["ratio_to_faster_ultralytics_run"].is_null() && r.get("ratio_to_faster_ultralytics_run").is_some());
        assert!(
            r["mean_stage_ms"]["forward_ms"].as_f64().unwrap() > 0.0,
            "{name}: the stage split"
        );
        // every variant runs the same weights on the same frames: about the same instances
        // (a borderline detection may come and go with bf16 or Winograd rounding)
        let (got, exact) = (
            r["instances_per_frame"].as_f64().unwrap(),
            variants["exact"]["instances_per_frame"].as_f64().unwrap(),
        );
        assert!(
            exact > 0.0 && (got - exact).abs() <= 0.5,
            "{name}: {got} instances per frame, exact {exact}"
        );
    }
}
