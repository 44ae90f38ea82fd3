//! Behaviour of the writer and readers together: round trip, recovery of cut files, errors.

use super::fox::pose_array_mm;
use super::*;
use crate::sim::{ProbePose, SectorGeometry};
use nalgebra::{Point3, Vector3};

fn geom() -> SectorGeometry {
    SectorGeometry::with_size(32, 40)
}

fn pose(i: u32) -> ProbePose {
    let a = f64::from(i) * 0.1;
    ProbePose::from_axes(
        Point3::new(1.0 + a, -2.0, 30.0),
        Vector3::new(a.cos(), a.sin(), 0.0),
        Vector3::new(0.0, 0.0, 1.0),
    )
}

fn sample(i: u32) -> SampleRecord {
    SampleRecord {
        index: i,
        phantom_seed: Some(7),
        volume: "phantom-7".into(),
        view: ViewKind::NearA4c,
        pose_mm_xyzw: pose(i).to_array(),
        angle_from_reference_deg: 1.5,
        plane_angle_from_reference_deg: 1.0,
        in_plane_angle_from_reference_deg: 0.5,
        render_seed: 99,
        special_case: false,
        artifacts: serde_json::json!({"gain_db": 1.0}),
        visible: vec!["LV".into()],
        source: None,
        cardiac_phase: None,
    }
}

/// Write `n` synthetic frames (image, labels, pose, sample) with a flush every `every` messages.
fn write_file(path: &std::path::Path, n: u32, every: usize) -> WriteSummary {
    let g = geom();
    let md = UsviewMetadata::new("test", g, serde_json::json!({"n": n}));
    let mut w = LogWriter::with_options(
        path,
        &md,
        WriterOptions {
            flush_every_messages: every,
            compress: true,
        },
    )
    .unwrap();
    for i in 0..n {
        let st = Stamp::periodic(i, 100_000_000);
        let img: Vec<u8> = (0..g.width * g.height).map(|p| (p as u32 * 7 + i) as u8).collect();
        let lbl: Vec<u8> = (0..g.width * g.height).map(|p| ((p as u32 + i) % 8) as u8).collect();
        w.write_mono8(topics::US_IMAGE, st, g.width, g.height, &img).unwrap();
        w.write_mono8(topics::US_LABELS, st, g.width, g.height, &lbl).unwrap();
        w.write_pose(st, &pose(i)).unwrap();
        w.write_sample(st, &sample(i)).unwrap();
    }
    w.finish().unwrap()
}

#[test]
fn frames_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("a.mcap");
    let s = write_file(&p, 5, 12);
    assert_eq!((s.messages, s.frames), (30, 5));
    assert!(s.chunks >= 2, "{s:?}");
    let (md, frames) = read_frames(&p).unwrap();
    assert_eq!(md.geometry, geom());
    assert_eq!(md.command, "test");
    assert_eq!(frames.len(), 5);
    for (i, f) in frames.iter().enumerate() {
        let i = i as u32;
        assert_eq!(f.index, i);
        assert_eq!(f.log_time_ns, u64::from(i) * 100_000_000);
        assert_eq!((f.width, f.height), (40, 32));
        assert_eq!(f.image[3], (3 * 7 + i) as u8);
        assert_eq!(f.labels.as_ref().unwrap()[5], ((5 + i) % 8) as u8);
        let (got, want) = (f.pose.unwrap(), pose(i).to_array());
        assert!(
            got.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12),
            "{got:?} vs {want:?}"
        );
        assert_eq!(f.phantom_seed, Some(7));
        assert_eq!(f.view, Some(ViewKind::NearA4c));
        assert_eq!(f.artifacts["gain_db"], 1.0);
    }
    let r = DatasetReader::open(&p).unwrap();
    let n = r.count();
    assert_eq!(n, 5);
}

#[test]
fn pose_in_frame_is_in_metres_and_reads_back_in_mm() {
    let p = pose(3);
    let m = probe_pose_in_frame(0, &p);
    let pos = m.pose.as_ref().unwrap().position.as_ref().unwrap();
    assert!((pos.x - p.origin().x / 1000.0).abs() < 1e-15);
    let back = pose_array_mm(&m).unwrap();
    for (a, b) in back.iter().zip(p.to_array()) {
        assert!((a - b).abs() < 1e-9);
    }
}

#[test]
fn cut_file_recovers_whole_frames() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("a.mcap");
    write_file(&p, 20, 6); // one chunk per frame
    let bytes = std::fs::read(&p).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let mut r = DatasetReader::open(&cut).unwrap().quiet();
    let frames: Vec<_> = r.by_ref().collect::<Result<_, _>>().unwrap();
    assert!(frames.len() >= 5 && frames.len() < 20, "{} frames", frames.len());
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.index as usize, i);
        assert!(f.labels.is_some() && f.sample.is_some(), "frame {i} is whole");
    }
    let t = r.truncation().expect("truncation reported");
    assert_eq!(t.messages_recovered, 6 * frames.len() as u64);
    assert_eq!(t.frames_recovered, frames.len() as u64);
}

/// Start offsets and lengths of the chunks of a finished file (from its summary).
fn chunk_spans(bytes: &[u8]) -> Vec<(usize, usize)> {
    let summary = mcap::Summary::read(bytes).unwrap().expect("a summary");
    summary
        .chunk_indexes
        .iter()
        .map(|c| (c.chunk_start_offset as usize, c.chunk_length as usize))
        .collect()
}

#[test]
fn damaged_chunks_are_skipped_and_the_rest_is_read() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("a.mcap");
    write_file(&p, 20, 6); // one chunk per frame (6 messages)
    let bytes = std::fs::read(&p).unwrap();
    let spans = chunk_spans(&bytes);
    assert_eq!(spans.len(), 20);
    let read = |b: &[u8], name: &str| {
        let f = dir.path().join(name);
        std::fs::write(&f, b).unwrap();
        let mut r = DatasetReader::open(&f).unwrap().quiet();
        let frames: Vec<_> = r.by_ref().collect::<Result<_, _>>().unwrap();
        (frames, r.truncation())
    };
    // one flipped byte inside the compressed data of chunk 1 (and, variant, of chunks 5 and 6)
    for damaged in [vec![1usize], vec![5, 6]] {
        let mut b = bytes.clone();
        for &c in &damaged {
            let (start, len) = spans[c];
            b[start + len - 10] ^= 0x5a;
        }
        let (frames, t) = read(&b, "flipped.mcap");
        let indices: Vec<u32> = frames.iter().map(|f| f.index).collect();
        let want: Vec<u32> = (0..20).filter(|i| !damaged.contains(&(*i as usize))).collect();
        assert_eq!(indices, want, "every intact chunk is read, in order");
        assert!(frames.iter().all(|f| f.labels.is_some() && f.sample.is_some()));
        let t = t.expect("the damage is reported");
        assert_eq!(t.chunks_skipped, damaged.len() as u64);
        assert_eq!(
            t.messages_lost,
            6 * damaged.len() as u64,
            "counted from the message indexes"
        );
        assert_eq!(t.messages_recovered, 6 * want.len() as u64);
        assert!(t.cause.contains("damaged chunk"), "{}", t.cause);
    }
    // damaged framing (the length of chunk 3): the summary index leads to chunk 4
    let mut b = bytes.clone();
    b[spans[3].0 + 8] ^= 0x40;
    let (frames, t) = read(&b, "framing.mcap");
    assert_eq!(frames.len(), 19, "{t:?}");
    assert!(!frames.iter().any(|f| f.index == 3));
    assert!(t.unwrap().cause.contains("next indexed chunk"));
    // the same damage in a file without its summary (cut after chunk 10): the scan ends there
    let mut b = bytes[..spans[10].0 + spans[10].1].to_vec();
    b[spans[3].0 + 8] ^= 0x40;
    let (frames, t) = read(&b, "framing-cut.mcap");
    assert_eq!(frames.len(), 3);
    assert!(t.is_some());
}

#[test]
fn unfinished_file_keeps_what_was_flushed() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("crash.mcap");
    let g = geom();
    let md = UsviewMetadata::new("test", g, serde_json::Value::Null);
    let mut w = LogWriter::with_options(
        &p,
        &md,
        WriterOptions {
            flush_every_messages: 1000,
            compress: false,
        },
    )
    .unwrap();
    let img = vec![1u8; g.width * g.height];
    for i in 0..3 {
        w.write_mono8(topics::US_IMAGE, Stamp::new(i, u64::from(i)), g.width, g.height, &img)
            .unwrap();
    }
    w.flush().unwrap();
    w.write_mono8(topics::US_IMAGE, Stamp::new(3, 3), g.width, g.height, &img)
        .unwrap();
    let partial = w.partial_path().to_path_buf();
    std::mem::forget(w); // a crash: no finish, no drop
                         // the file never reached its name: a reader of `p` sees no half-written file
    assert!(!p.exists());
    assert!(partial
        .file_name()
        .unwrap()
        .to_string_lossy()
        .starts_with("crash.partial-"));
    let mut r = DatasetReader::open(&partial).unwrap().quiet();
    let n = r.by_ref().count();
    assert_eq!(n, 3, "{:?}", r.truncation());
    // The last frame's chunk is partly on disk (or not at all): either way it is dropped.
    assert_eq!(r.truncation().unwrap().messages_recovered, 3);
}

#[test]
fn bad_inputs_are_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let garbage = dir.path().join("g.mcap");
    std::fs::write(&garbage, b"this is not an mcap file at all, just text\n".repeat(50)).unwrap();
    let e = DatasetReader::open(&garbage).err().expect("garbage is an error");
    assert!(matches!(e, LogError::NotMcap { .. }), "{e}");
    let empty = dir.path().join("e.mcap");
    std::fs::write(&empty, b"").unwrap();
    assert!(matches!(DatasetReader::open(&empty), Err(LogError::NotMcap { .. })));
    // Valid magic, garbage after it.
    let mut bytes = mcap::MAGIC.to_vec();
    bytes.extend((0..4000u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8));
    let half = dir.path().join("h.mcap");
    std::fs::write(&half, bytes).unwrap();
    let e = DatasetReader::open(&half).err().expect("damaged is an error");
    assert!(!e.to_string().contains('\n'), "{e}");
    assert!(matches!(
        DatasetReader::open(dir.path().join("missing.mcap")),
        Err(LogError::Io { .. })
    ));

    // A valid MCAP without the usview record.
    let plain = dir.path().join("plain.mcap");
    {
        let f = std::io::BufWriter::new(std::fs::File::create(&plain).unwrap());
        let mut w = mcap::Writer::new(f).unwrap();
        w.finish().unwrap();
    }
    let e = DatasetReader::open(&plain).err().unwrap();
    assert!(matches!(e, LogError::MissingMetadata { .. }), "{e}");
    assert!(e.to_string().contains("usview"));
}

#[test]
fn writer_refuses_unknown_topics_and_wrong_schemas() {
    let dir = tempfile::tempdir().unwrap();
    let md = UsviewMetadata::new("test", geom(), serde_json::Value::Null);
    let mut w = LogWriter::create(dir.path().join("w.mcap"), &md).unwrap();
    let st = Stamp::new(0, 0);
    assert!(matches!(
        w.write_json("/made/up", st, &1),
        Err(LogError::UnknownTopic(_))
    ));
    assert!(matches!(
        w.write_json(topics::US_IMAGE, st, &1),
        Err(LogError::WrongSchema { .. })
    ));
    let tf = probe_image_transform(0);
    assert!(matches!(
        w.write_proto(topics::US_IMAGE, st, &tf),
        Err(LogError::WrongSchema { .. })
    ));
    assert!(w.write_mono8(topics::US_IMAGE, st, 4, 4, &[0; 15]).is_err());
    w.write_json(topics::RL_STEP, st, &serde_json::json!({"step": 0}))
        .unwrap();
    w.finish().unwrap();
    assert!(matches!(
        w.write_json(topics::RL_STEP, st, &1),
        Err(LogError::Finished { .. })
    ));
}

#[test]
fn deterministic_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    write_file(&a, 4, 10);
    write_file(&b, 4, 10);
    assert_eq!(std::fs::read(a).unwrap(), std::fs::read(b).unwrap());
}

/// Heart-like class blobs: overlapping ellipses drawn in class order, as in a label slice.
fn blob_map(w: usize, h: usize, seed: u64) -> Vec<u8> {
    use rand::RngExt;
    let mut rng = crate::util::rng(seed, 0);
    let mut m = vec![0u8; w * h];
    for class in 0..7u8 {
        let (cx, cy) = (
            rng.random_range(0.25..0.75) * w as f64,
            rng.random_range(0.25..0.75) * h as f64,
        );
        let (a, b) = (
            rng.random_range(0.08..0.2) * w as f64,
            rng.random_range(0.08..0.2) * h as f64,
        );
        let th: f64 = rng.random_range(0.0..std::f64::consts::PI);
        for r in 0..h {
            for c in 0..w {
                let (x, y) = (c as f64 + 0.5 - cx, r as f64 + 0.5 - cy);
                let (u, v) = (x * th.cos() + y * th.sin(), -x * th.sin() + y * th.cos());
                if (u / a).powi(2) + (v / b).powi(2) <= 1.0 {
                    m[r * w + c] = class + 1;
                }
            }
        }
    }
    m
}

#[test]
fn yolo_export_round_trip_iou() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (128, 112);
    let mut yw = yolo::YoloWriter::new(dir.path(), polygon::PolygonOptions::default()).unwrap();
    let maps: Vec<Vec<u8>> = (0..4).map(|s| blob_map(w, h, s)).collect();
    for (i, m) in maps.iter().enumerate() {
        let split = if i == 3 { "val" } else { "train" };
        let img: Vec<u8> = m.iter().map(|&c| c * 30).collect();
        yw.add(split, &format!("s_{i:03}"), w, h, &img, m).unwrap();
    }
    let yaml = yw.finish().unwrap();
    let text = std::fs::read_to_string(&yaml).unwrap();
    assert!(text.contains("train: images/train") && text.contains("val: images/val") && !text.contains("test:"));
    assert!(text.contains("0: RV") && text.contains("6: AO"), "{text}");
    let samples = yolo::read_dataset(&yaml).unwrap();
    assert_eq!(samples.len(), 4);
    for s in &samples {
        let i: usize = s.image_path.file_stem().unwrap().to_str().unwrap()[2..]
            .parse()
            .unwrap();
        assert_eq!((s.width, s.height), (w, h));
        assert_eq!(s.image, maps[i].iter().map(|&c| c * 30).collect::<Vec<_>>());
        for code in 1..=7u8 {
            let a = maps[i].iter().filter(|&&c| c == code).count();
            if a < 30 {
                continue;
            }
            let inter = maps[i]
                .iter()
                .zip(&s.class_map)
                .filter(|(x, y)| **x == code && **y == code)
                .count();
            let union = maps[i]
                .iter()
                .zip(&s.class_map)
                .filter(|(x, y)| **x == code || **y == code)
                .count();
            let iou = inter as f64 / union as f64;
            assert!(iou > 0.9, "sample {i} class {} IoU {iou:.3}", code - 1);
        }
    }
}

#[test]
fn dataset_source_reads_mcap_and_yolo_alike() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("a.mcap");
    write_file(&p, 3, 100);
    let src = DatasetSource::open(&p).unwrap();
    assert_eq!(src.geometry(), Some(geom()));
    let frames: Vec<DatasetFrame> = src.collect::<Result<_, _>>().unwrap();
    assert_eq!(frames.len(), 3);

    let mut yw = yolo::YoloWriter::new(dir.path().join("y"), polygon::PolygonOptions::default()).unwrap();
    for (i, f) in frames.iter().enumerate() {
        let split = if i == 0 { "val" } else { "train" };
        let map = blob_map(f.width, f.height, i as u64);
        yw.add(split, &format!("f{i}"), f.width, f.height, &f.image, &map)
            .unwrap();
    }
    let yaml = yw.finish().unwrap();
    let mut src = DatasetSource::open_split(&yaml, Some("train")).unwrap();
    assert_eq!(src.len_hint(), Some(2));
    let a = src.next().unwrap().unwrap();
    assert_eq!(src.geometry(), Some(SectorGeometry::with_size(32, 40)));
    assert_eq!(a.image, frames[1].image);
    assert!(a.labels.unwrap().iter().any(|&c| c > 0));
    assert_eq!(src.count(), 1);
}

#[test]
fn seeds_are_strings_in_json_and_old_numbers_still_read() {
    let mut s = sample(3);
    s.render_seed = 4_193_085_485_352_532_715; // above 2^53: a JavaScript number would round it
    s.phantom_seed = Some(u64::MAX);
    let v = serde_json::to_value(&s).unwrap();
    assert_eq!(v["render_seed"], "4193085485352532715");
    assert_eq!(v["phantom_seed"], "18446744073709551615");
    assert_eq!(serde_json::from_value::<SampleRecord>(v).unwrap(), s);
    // files written before: numbers (exact in serde_json), null phantom seed, null artifacts
    let mut old = serde_json::to_value(sample(3)).unwrap();
    old["render_seed"] = serde_json::json!(4_193_085_485_352_532_715u64);
    old["phantom_seed"] = serde_json::Value::Null;
    old["artifacts"] = serde_json::Value::Null;
    let text = old.to_string();
    let r: SampleRecord = serde_json::from_str(&text).unwrap();
    assert_eq!((r.render_seed, r.phantom_seed), (4_193_085_485_352_532_715, None));
    // absent optional fields are not written
    let v = serde_json::to_value(&r).unwrap();
    assert!(v.get("phantom_seed").is_none() && v.get("artifacts").is_none() && v.get("source").is_none());
    for bad in [r#""-1""#, r#""12a""#, "-1", "1.5"] {
        let mut o = serde_json::to_value(sample(0)).unwrap();
        o["render_seed"] = serde_json::from_str(bad).unwrap();
        let e = serde_json::from_value::<SampleRecord>(o).unwrap_err().to_string();
        assert!(!e.contains('\n'), "{e}");
    }
}
