//! The segmenter's training-set builder end to end (`make seg-data` in small): simulated views
//! and a closed-loop run log merged by `usview merge-data`; every merged frame keeps its ground
//! truth (the class map it was rendered with) and names its origin: the input file and frame, and
//! for loop frames the episode, step and perception. Tiny phantoms (2 mm voxels) and 64 px frames.

use std::collections::HashMap;
use usview::logs::{read_frames, DatasetFrame, ViewKind};

mod common;
use common::{agent, s, usview};

fn run(args: &[&str]) -> String {
    let out = usview().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "usview {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// `simulate` of 6 random views of tiny phantoms 1 and 2 (64 px, 2 mm voxels) up to
/// `max_angle_deg` through windows shifted up to 10 mm; the caller adds `--out` and the rest.
fn wide_views<'a>(max_angle_deg: &'a str, seed: &'a str) -> Vec<&'a str> {
    vec![
        "simulate",
        "--phantom-seeds",
        "1,2",
        "--views",
        "random",
        "--max-angle-deg",
        max_angle_deg,
        "--shift-mm",
        "10",
        "--count",
        "6",
        "--size",
        "64",
        "--spacing-mm",
        "2",
        "--seed",
        seed,
    ]
}

#[test]
fn merged_dataset_keeps_ground_truth_and_provenance() {
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("sim.mcap");
    let run_log = dir.path().join("run.mcap");
    let merged = dir.path().join("merged.mcap");
    let merged_all = dir.path().join("merged-all.mcap");
    let summary = dir.path().join("merged.json");
    let mut args = wide_views("60", "5");
    args.extend(["--out", s(&sim)]);
    run(&args);
    run(&[
        "acquire",
        "--robot-sim",
        "--perception",
        "labels",
        "--phantom-seeds",
        "1,2",
        "--spacing-mm",
        "2",
        "--image-size",
        "64",
        "--episodes",
        "2",
        "--start-mix",
        "spec",
        "--scene-cell-mm",
        "8",
        "--weights",
        s(&agent()),
        "--out",
        s(&run_log),
    ]);
    let (_, sim_frames) = read_frames(&sim).unwrap();
    let (_, run_frames) = read_frames(&run_log).unwrap();
    assert_eq!(sim_frames.len(), 6);
    assert!(run_frames.len() >= 8, "two episodes of at least 4 frames");

    let stdout = run(&[
        "merge-data",
        "--data",
        s(&sim),
        "--data",
        s(&run_log),
        "--every",
        "1,2",
        "--out",
        s(&merged),
        "--json",
        s(&summary),
    ]);
    assert!(stdout.contains("hold repeats dropped"), "{stdout}");
    run(&["merge-data", "--data", s(&run_log), "--out", s(&merged_all)]);
    let (meta, frames) = read_frames(&merged).unwrap();
    assert_eq!(meta.command, "merge-data");
    let (_, all) = read_frames(&merged_all).unwrap();

    // every run frame that is not a hold's repeat is kept by the stride-1 merge, in order
    let key = |f: &DatasetFrame| {
        let src = f.sample.as_ref().unwrap().source.clone().unwrap();
        (
            src.episode.unwrap(),
            f.sample.as_ref().unwrap().pose_mm_xyzw.map(f64::to_bits),
        )
    };
    let mut distinct = run_frames.iter().map(key).collect::<Vec<_>>();
    distinct.dedup();
    assert_eq!(all.len(), distinct.len(), "exactly the hold repeats are dropped");
    assert!(all.len() < run_frames.len(), "the stop rule's holds repeat the view");
    assert_eq!(all.iter().map(key).collect::<Vec<_>>(), distinct);

    // the stride-2 merge: all 6 simulated views, then every other distinct run frame
    assert_eq!(frames.len(), 6 + all.len().div_ceil(2));
    let by_file: HashMap<&str, &[DatasetFrame]> = [("sim.mcap", &sim_frames[..]), ("run.mcap", &run_frames[..])].into();
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.index as usize, i, "renumbered");
        let rec = f.sample.as_ref().expect("a sample record");
        assert_eq!(rec.index as usize, i);
        let src = rec.source.as_ref().expect("provenance");
        let file = src.file.as_deref().unwrap();
        let original = &by_file[file][src.file_index.unwrap() as usize];
        assert_eq!(original.index, src.file_index.unwrap());
        // ground truth and image travel unchanged
        assert_eq!(f.labels, original.labels, "frame {i}: class map");
        assert!(f.labels.is_some());
        assert_eq!(f.image, original.image, "frame {i}: image");
        assert_eq!(f.pose, original.pose);
        if i < 6 {
            assert_eq!(file, "sim.mcap");
            assert_eq!(src.command.as_deref(), Some("simulate"));
            assert_eq!(rec.view, ViewKind::Random);
            assert!(src.episode.is_none());
            assert!(
                f.labels.as_ref().unwrap().iter().any(|&c| c > 0),
                "random views show the heart"
            );
        } else {
            assert_eq!(file, "run.mcap");
            assert_eq!(rec.view, ViewKind::Acquired);
            assert_eq!(src.command.as_deref(), Some("acquire"));
            assert_eq!(src.perception.as_deref(), Some("labels"));
            assert!(src.episode.unwrap() < 2 && src.step.is_some());
            assert!(rec.artifacts.is_object(), "loop frames record their artifacts");
        }
    }
    // the simulated wide views are shifted off the window and turned up to 60 deg
    assert!(sim_frames
        .iter()
        .all(|f| f.sample.as_ref().unwrap().angle_from_reference_deg <= 60.0 + 1e-9));
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&summary).unwrap()).unwrap();
    assert_eq!(j["frames"].as_u64().unwrap() as usize, frames.len());
    assert_eq!(
        j["inputs"][1]["frames_read"].as_u64().unwrap() as usize,
        run_frames.len()
    );

    // an output onto an input is refused and the input is left as it was
    let before = std::fs::read(&sim).unwrap();
    let out = usview()
        .args(["merge-data", "--data", s(&sim), "--out", s(&sim)])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("is also an input"), "{err}");
    assert_eq!(std::fs::read(&sim).unwrap(), before);
    // and a stride list that does not match the inputs is a one-line error
    let out = usview()
        .args(["merge-data", "--data", s(&sim), "--every", "1,2", "--out", s(&merged)])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("one per --data"));
}

/// `simulate --small-chamber-px`: every view holds a chamber of LV/RV/LA/RA inside the window
/// (scaled to the frame size) beside the two visible ones; the flag is recorded; a bad window is a
/// one-line error that writes nothing.
#[test]
fn small_chamber_views_hold_a_sliver() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("small.mcap");
    let common = wide_views("90", "9");
    // 40..190 px of a 256 x 256 frame = 2.5..11.9 px of this 64 x 64 one
    let mut args = common.to_vec();
    args.extend(["--small-chamber-px", "40..190", "--out", s(&out)]);
    run(&args);
    let (meta, frames) = read_frames(&out).unwrap();
    assert_eq!(frames.len(), 6);
    assert_eq!(meta.config["args"]["small_chamber_px"], "40..190", "recorded");
    let (lo, hi) = (40.0 / 16.0, 190.0 / 16.0);
    for (i, f) in frames.iter().enumerate() {
        let map = f.labels.as_ref().unwrap();
        let counts: Vec<f64> = (1u8..=4)
            .map(|c| map.iter().filter(|&&m| m == c).count() as f64)
            .collect();
        assert!(
            counts.iter().any(|&n| n >= lo && n < hi),
            "frame {i}: chamber pixel counts {counts:?} miss [{lo}, {hi})"
        );
        assert!(
            counts.iter().filter(|&&n| n >= 40.0 / 16.0).count() >= 2,
            "frame {i}: two chambers visible"
        );
    }
    // without the flag the same seed draws other views
    let plain = dir.path().join("plain.mcap");
    let mut args = common.to_vec();
    args.extend(["--out", s(&plain)]);
    run(&args);
    assert_ne!(read_frames(&plain).unwrap().1[0].labels, frames[0].labels);

    for (bad, msg) in [
        ("190..40", "empty window"),
        ("x..4", "not a pixel count"),
        ("40", "MIN..MAX"),
    ] {
        let o = dir.path().join("bad.mcap");
        let mut args = common.to_vec();
        args.extend(["--small-chamber-px", bad, "--out", s(&o)]);
        let r = usview().args(&args).output().unwrap();
        assert!(!r.status.success());
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(err.contains(msg), "{bad}: {err}");
        assert!(!o.exists(), "{bad}: nothing written");
    }
}
