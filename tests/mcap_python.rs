//! usview MCAP files read by independent readers: the PyPI `mcap` + `mcap-protobuf-support`
//! decoders (tests/data/read_mcap.py, run with `$USVIEW_PYTHON`), and our own reader on files cut
//! short or not MCAP at all.

use nalgebra::{Point3, Vector3};
use std::path::Path;
use std::process::Command;
use usview::logs::{
    self, topics, DatasetReader, LogWriter, SampleRecord, Stamp, UsviewMetadata, ViewKind, WriterOptions,
};
use usview::sim::{ProbePose, SectorGeometry};

const FRAMES: u32 = 6;

fn pose(i: u32) -> ProbePose {
    let a = f64::from(i) * 0.05;
    ProbePose::from_axes(
        Point3::new(10.0, 20.0 + a, 30.0),
        Vector3::new(a.cos(), 0.0, a.sin()),
        Vector3::new(-a.sin(), 0.0, a.cos()),
    )
}

/// A few synthetic frames: gradient image, two-class label map, pose, sample record, and one
/// RL-step record between frames.
fn write_synthetic(path: &Path, geom: SectorGeometry, flush_every: usize) {
    let md = UsviewMetadata::new("test", geom, serde_json::json!({"synthetic": true, "frames": FRAMES}));
    let opts = WriterOptions {
        flush_every_messages: flush_every,
        compress: true,
    };
    let mut w = LogWriter::with_options(path, &md, opts).expect("create");
    let (wd, ht) = (geom.width, geom.height);
    let mask = geom.sector_mask();
    for i in 0..FRAMES {
        let st = Stamp::periodic(i, 50_000_000);
        let img: Vec<u8> = (0..wd * ht)
            .map(|p| if mask[p] == 1 { ((p % wd) * 255 / wd) as u8 } else { 0 })
            .collect();
        let lbl: Vec<u8> = (0..wd * ht)
            .map(|p| if mask[p] == 1 { 1 + u8::from(p % wd > wd / 2) } else { 0 })
            .collect();
        w.write_mono8(topics::US_IMAGE, st, wd, ht, &img).unwrap();
        w.write_mono8(topics::US_LABELS, st, wd, ht, &lbl).unwrap();
        w.write_pose(st, &pose(i)).unwrap();
        let rec = SampleRecord {
            index: i,
            phantom_seed: Some(100 + u64::from(i)),
            volume: format!("phantom-{}", 100 + i),
            view: ViewKind::A4c,
            pose_mm_xyzw: pose(i).to_array(),
            angle_from_reference_deg: 0.0,
            plane_angle_from_reference_deg: 0.0,
            in_plane_angle_from_reference_deg: 0.0,
            render_seed: u64::from(i),
            special_case: false,
            artifacts: serde_json::json!({}),
            visible: vec!["LV".into(), "RV".into()],
            source: None,
            cardiac_phase: None,
        };
        w.write_sample(st, &rec).unwrap();
    }
    w.write_json(
        topics::RL_STEP,
        Stamp::new(FRAMES, 1_000_000_000),
        &serde_json::json!({"step": 0, "reward": 0.5}),
    )
    .unwrap();
    let s = w.finish().unwrap();
    assert_eq!(s.messages, u64::from(FRAMES) * 6 + 1);
}

#[test]
fn python_mcap_reader_decodes_our_file() {
    let Ok(python) = std::env::var("USVIEW_PYTHON") else {
        eprintln!("skipped: USVIEW_PYTHON is not set (`. scripts/env.sh` sets it)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("synthetic.mcap");
    let geom = SectorGeometry::with_size(48, 64);
    write_synthetic(&path, geom, 10);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/read_mcap.py");
    let out = Command::new(&python)
        .arg(&script)
        .arg(&path)
        .output()
        .expect("run the python reader");
    assert!(
        out.status.success(),
        "read_mcap.py failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");

    let n = u64::from(FRAMES);
    for (topic, count) in [
        ("/us/image", n),
        ("/us/labels", n),
        ("/tf", 2 * n),
        ("/probe/pose", n),
        ("/dataset/sample", n),
        ("/rl/step", 1),
    ] {
        assert_eq!(v["counts"][topic], count, "{topic}: {}", v["counts"]);
    }
    assert_eq!(v["schemas"]["/us/image"][0], "foxglove.RawImage");
    assert_eq!(v["schemas"]["/tf"][0], "foxglove.FrameTransform");
    assert_eq!(v["schemas"]["/probe/pose"][0], "foxglove.PoseInFrame");
    assert_eq!(
        v["schemas"]["/dataset/sample"],
        serde_json::json!(["usview.DatasetSample", "jsonschema", "json"])
    );
    assert_eq!(v["image_sizes"]["/us/image"], serde_json::json!([[64, 48, "mono8"]]));
    assert_eq!(v["image_sizes"]["/us/labels"], serde_json::json!([[64, 48, "mono8"]]));
    assert_eq!(v["label_values"], serde_json::json!([0, 1, 2]));
    assert_eq!(v["frames"]["/us/image"], serde_json::json!([0, FRAMES - 1, FRAMES]));
    assert_eq!(v["timestamps_match_log_time"], true);
    assert_eq!(v["log_time_range"], serde_json::json!([0, 1_000_000_000u64]));
    assert_eq!(
        v["first"]["/tf"],
        serde_json::json!({"parent": "world", "child": "probe"})
    );
    let pos = &v["first"]["/probe/pose"]["position"];
    assert!((pos[0].as_f64().unwrap() - 0.010).abs() < 1e-12, "metres: {pos}");
    assert_eq!(
        v["first"]["/dataset/sample"]["phantom_seed"], "100",
        "seeds are decimal strings"
    );
    assert_eq!(v["first"]["/dataset/sample"]["view"], "a4c");

    let md = &v["metadata"]["usview"];
    assert_eq!(md["height"], "48");
    assert_eq!(md["width"], "64");
    assert_eq!(md["depth_mm"], "160");
    assert_eq!(md["half_angle_deg"], "40");
    assert_eq!(md["apex_row"], "-0.5");
    assert_eq!(md["apex_col"], "31.5");
    assert_eq!(md["tool_version"], env!("CARGO_PKG_VERSION"));
    let cfg: serde_json::Value = serde_json::from_str(md["config"].as_str().unwrap()).unwrap();
    assert_eq!(cfg["frames"], FRAMES);
}

/// Where the summary section of a whole MCAP file starts (its footer's `summary_start`): the
/// messages lie before it (the summary repeats the schemas, which are not small).
fn summary_start(bytes: &[u8]) -> usize {
    let footer = bytes.len() - mcap::MAGIC.len() - 20;
    u64::from_le_bytes(bytes[footer..footer + 8].try_into().unwrap()) as usize
}

#[test]
fn file_cut_in_half_is_recovered_up_to_the_cut() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("full.mcap");
    let geom = SectorGeometry::with_size(48, 64);
    write_synthetic(&path, geom, 6);
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..summary_start(&bytes) / 2]).unwrap();

    let mut r = DatasetReader::open(&cut).expect("a cut file still opens").quiet();
    assert_eq!(r.geometry(), &geom);
    let frames: Vec<_> = r.by_ref().collect::<Result<_, _>>().expect("whole frames only");
    assert!(
        !frames.is_empty() && frames.len() < FRAMES as usize,
        "{} frames",
        frames.len()
    );
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.index as usize, i);
        assert!(f.labels.is_some() && f.pose.is_some() && f.sample.is_some());
        assert_eq!(f.phantom_seed, Some(100 + i as u64));
    }
    let t = r.truncation().expect("the cut is reported");
    assert_eq!(t.frames_recovered, frames.len() as u64);
    assert_eq!(t.messages_recovered, 6 * frames.len() as u64);
    assert!(!t.cause.is_empty());

    // The full file reads whole, without a truncation.
    let mut full = DatasetReader::open(&path).unwrap();
    assert_eq!(full.by_ref().count(), FRAMES as usize);
    assert!(full.truncation().is_none());
}

#[test]
fn garbage_is_an_error_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let garbage = dir.path().join("garbage.mcap");
    let noise: Vec<u8> = (0..10_000u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 11) as u8)
        .collect();
    std::fs::write(&garbage, &noise).unwrap();
    let e = DatasetReader::open(&garbage).err().expect("error");
    let msg = e.to_string();
    assert!(msg.contains("not an MCAP file") && !msg.contains('\n'), "{msg}");

    // Valid magic followed by noise, and a whole file with its middle overwritten.
    let mut magic_noise = mcap::MAGIC.to_vec();
    magic_noise.extend(&noise);
    std::fs::write(&garbage, &magic_noise).unwrap();
    assert!(DatasetReader::open(&garbage).is_err());

    let path = dir.path().join("full.mcap");
    write_synthetic(&path, SectorGeometry::with_size(48, 64), 6);
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = summary_start(&bytes) / 2;
    bytes[mid..mid + 200].copy_from_slice(&noise[..200]);
    std::fs::write(&garbage, &bytes).unwrap();
    let mut r = DatasetReader::open(&garbage).unwrap().quiet();
    let n = r.by_ref().filter(Result::is_ok).count();
    assert!(n < FRAMES as usize);
    assert!(r.truncation().is_some());
    let _ = logs::read_frames(&garbage); // either a clean error or the frames before the damage
}

fn usview(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_usview"))
        .args(args)
        .output()
        .expect("run usview")
}

/// `simulate` -> independent reader, our reader, `export-yolo` -> YOLO reader: the exported
/// polygons rasterise back to the logged class maps.
#[test]
fn simulate_then_export_yolo_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let mcap = dir.path().join("sim.mcap");
    let m = mcap.to_str().unwrap();
    let out = usview(&[
        "simulate",
        "--phantom-seeds",
        "1..2",
        "--views",
        "near-a4c",
        "--count",
        "5",
        "--size",
        "96",
        "--spacing-mm",
        "2",
        "--seed",
        "4",
        "--out",
        m,
    ]);
    assert!(
        out.status.success(),
        "simulate failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );

    if let Ok(python) = std::env::var("USVIEW_PYTHON") {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/read_mcap.py");
        let o = Command::new(python).arg(script).arg(&mcap).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        for t in [
            "/us/image",
            "/us/labels",
            "/us/annotations",
            "/probe/pose",
            "/dataset/sample",
        ] {
            assert_eq!(v["counts"][t], 5, "{t}");
        }
        assert_eq!(v["metadata"]["usview"]["command"], "simulate");
        assert_eq!(v["image_sizes"]["/us/image"], serde_json::json!([[96, 96, "mono8"]]));
    }

    let (md, frames) = logs::read_frames(&mcap).unwrap();
    assert_eq!((md.geometry.width, md.geometry.height), (96, 96));
    assert_eq!(frames.len(), 5);
    for (k, f) in frames.iter().enumerate() {
        let s = f.sample.as_ref().unwrap();
        assert_eq!(f.phantom_seed, Some(1 + k as u64 % 2), "round-robin volumes");
        assert!(s.angle_from_reference_deg <= 30.0 + 1e-9);
        assert!(f.image.iter().any(|&p| p > 0) && f.labels.as_ref().unwrap().iter().all(|&c| c <= 7));
    }

    let yolo_dir = dir.path().join("yolo");
    let out = usview(&[
        "export-yolo",
        "--data",
        m,
        "--out",
        yolo_dir.to_str().unwrap(),
        "--val-fraction",
        "0.2",
    ]);
    assert!(
        out.status.success(),
        "export-yolo failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let samples = logs::yolo::read_dataset(yolo_dir.join("data.yaml")).unwrap();
    assert_eq!(samples.len(), 5);
    assert_eq!(samples.iter().filter(|s| s.split == "val").count(), 1);
    for s in &samples {
        let idx: usize = s
            .image_path
            .file_stem()
            .unwrap()
            .to_str()
            .unwrap()
            .rsplit('_')
            .next()
            .unwrap()
            .parse()
            .unwrap();
        let f = &frames[idx];
        assert_eq!(s.image, f.image, "PNG holds the logged image");
        let labels = f.labels.as_ref().unwrap();
        for code in 1..=7u8 {
            let area = labels.iter().filter(|&&c| c == code).count();
            if area < 150 {
                continue; // thin valve bands and slivers lose more to simplification
            }
            let inter = labels
                .iter()
                .zip(&s.class_map)
                .filter(|(a, b)| **a == code && **b == code)
                .count();
            let union = labels
                .iter()
                .zip(&s.class_map)
                .filter(|(a, b)| **a == code || **b == code)
                .count();
            let iou = inter as f64 / union as f64;
            assert!(iou > 0.9, "frame {idx} class {}: IoU {iou:.3} (area {area})", code - 1);
        }
    }
}

#[test]
fn commands_fail_with_one_line_on_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let garbage = dir.path().join("garbage.mcap");
    std::fs::write(&garbage, b"\x00\x01 definitely not an mcap").unwrap();
    let out = usview(&[
        "export-yolo",
        "--data",
        garbage.to_str().unwrap(),
        "--out",
        dir.path().join("y").to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains("not an MCAP file"), "{err}");
    let out = usview(&[
        "simulate",
        "--phantom-seeds",
        "3..1",
        "--views",
        "a4c",
        "--count",
        "2",
        "--out",
        "x.mcap",
    ]);
    assert_eq!(out.status.code(), Some(1));
    assert_eq!(String::from_utf8_lossy(&out.stderr).trim_end().lines().count(), 1);
}
