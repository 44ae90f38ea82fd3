//! The beating heart in the simulator and the loop (docs/anatomy.md, "The beating heart"):
//! `--heart-rate` renders each frame at the phase of its simulated time, deterministically;
//! end-diastole is the still heart; ECG gating shows the loop the still heart only; without the
//! flag nothing changes. Tiny phantoms (2 mm voxels) and 64 px frames.

use std::path::Path;
use std::process::Command;
use usview::logs::read_frames;

mod common;
use common::{agent, s, usview};

fn ok(c: &mut Command) -> String {
    let o = c.output().unwrap();
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn simulate(out: &Path, extra: &[&str]) {
    ok(usview()
        .args([
            "simulate",
            "--phantom-seeds",
            "2",
            "--views",
            "a4c",
            "--count",
            "8",
            "--size",
            "64",
            "--spacing-mm",
            "2",
            "--seed",
            "3",
            "--out",
        ])
        .arg(out)
        .args(extra));
}

fn acquire(out: &Path, extra: &[&str]) -> serde_json::Value {
    let json = out.with_extension("json");
    ok(usview()
        .args([
            "acquire",
            "--robot-sim",
            "--perception",
            "labels",
            "--phantom-seeds",
            "107",
            "--spacing-mm",
            "2",
            "--image-size",
            "64",
            "--scene-cell-mm",
            "8",
            "--episodes",
            "2",
            "--start-mix",
            "spec",
            "--weights",
        ])
        .arg(agent())
        .args(["--out", s(out), "--json", s(&json)])
        .args(extra));
    serde_json::from_slice(&std::fs::read(json).unwrap()).unwrap()
}

#[test]
fn simulate_beats_from_end_diastole_and_repeats_itself() {
    let dir = tempfile::tempdir().unwrap();
    let (still, beat, again) = (
        dir.path().join("s.mcap"),
        dir.path().join("b.mcap"),
        dir.path().join("b2.mcap"),
    );
    simulate(&still, &[]);
    simulate(&beat, &["--heart-rate", "72"]);
    simulate(&again, &["--heart-rate", "72"]);
    let (_, fs) = read_frames(&still).unwrap();
    let (_, fb) = read_frames(&beat).unwrap();
    let (_, fa) = read_frames(&again).unwrap();
    // the same seed gives the same frames (the metadata names the output, so frames are compared)
    assert_eq!(fb, fa);
    // sample 0 is at t = 0: end-diastole, the still heart; later samples show other phases
    assert_eq!(fb[0].labels, fs[0].labels);
    assert_eq!(fb[0].image, fs[0].image);
    assert_eq!(fb[0].sample.as_ref().unwrap().cardiac_phase, Some(0.0));
    assert!(fs[0].sample.as_ref().unwrap().cardiac_phase.is_none());
    let differ = (1..8).filter(|&k| fb[k].labels != fs[k].labels).count();
    assert!(differ >= 5, "only {differ} of 7 frames show another phase");
    // the phases are those of t = k / 10 s at 72 bpm
    for (k, f) in fb.iter().enumerate() {
        let want = usview::volume::cycle::phase_at(k as f64 * 0.1, 72.0);
        assert!((f.sample.as_ref().unwrap().cardiac_phase.unwrap() - want).abs() < 1e-12);
    }
}

#[test]
fn the_loop_sees_the_beat_and_gating_sees_the_still_heart() {
    let dir = tempfile::tempdir().unwrap();
    let still = acquire(&dir.path().join("still.mcap"), &[]);
    let beating = acquire(
        &dir.path().join("beating.mcap"),
        &["--heart-rate", "72", "--gate", "none"],
    );
    let again = acquire(
        &dir.path().join("again.mcap"),
        &["--heart-rate", "72", "--gate", "none"],
    );
    // the default gate: the end-diastolic window
    let default = acquire(&dir.path().join("default.mcap"), &["--heart-rate", "72"]);
    assert_eq!(default["setup"]["gate"], "window");
    assert_eq!(default["setup"]["gate_phases"], serde_json::json!([0.97, 0.05]));
    let gated = acquire(&dir.path().join("gated.mcap"), &["--heart-rate", "72", "--gate", "ed"]);
    let actions = |j: &serde_json::Value| -> Vec<(u64, bool)> {
        j["episode_results"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| (e["steps"].as_u64().unwrap(), e["success"].as_bool().unwrap()))
            .collect()
    };
    // deterministic on the simulated clock
    assert_eq!(actions(&beating), actions(&again));
    // gated at end-diastole, every frame is the still heart: the same decisions as the still run
    assert_eq!(actions(&gated), actions(&still));
    let (_, gf) = read_frames(dir.path().join("gated.mcap")).unwrap();
    let (_, sf) = read_frames(dir.path().join("still.mcap")).unwrap();
    assert_eq!(gf.len(), sf.len());
    for (g, s) in gf.iter().zip(&sf) {
        assert_eq!(g.labels, s.labels);
        assert_eq!(g.sample.as_ref().unwrap().cardiac_phase, Some(0.0));
    }
    // gating waits a beat per frame; the beating run's clock advances a frame period per frame
    let sim = |j: &serde_json::Value| j["setup"]["mean_sim_time_s"].as_f64().unwrap();
    assert!(
        sim(&gated) > 0.5 * sim(&beating),
        "{} vs {}",
        sim(&gated),
        sim(&beating)
    );
    assert!(still["setup"]["mean_sim_time_s"].is_null());
    // the beating run's frames show several phases
    let (_, bf) = read_frames(dir.path().join("beating.mcap")).unwrap();
    let mut phases: Vec<f64> = bf
        .iter()
        .map(|f| f.sample.as_ref().unwrap().cardiac_phase.unwrap())
        .collect();
    phases.dedup();
    assert!(phases.len() > 3, "{phases:?}");
    // a gate window: every frame inside the window's phases, the decisions on ED-like views
    let window = acquire(
        &dir.path().join("window.mcap"),
        &["--heart-rate", "72", "--gate", "window", "--gate-phases", "0.9..0.05"],
    );
    let (_, wf) = read_frames(dir.path().join("window.mcap")).unwrap();
    assert!(!wf.is_empty());
    for f in &wf {
        let psi = f.sample.as_ref().unwrap().cardiac_phase.unwrap();
        assert!(!(0.05 + 1e-9..0.9 - 1e-9).contains(&psi), "a frame at phase {psi}");
    }
    // per step, the window waits less than a beat and more than a frame period
    let per_step = |j: &serde_json::Value| sim(j) / j["mean_steps"].as_f64().unwrap();
    assert!(per_step(&window) < per_step(&gated) && per_step(&window) > per_step(&beating));
    assert_eq!(window["setup"]["gate_phases"], serde_json::json!([0.9, 0.05]));
    for bad in ["0.5", "0.2..0.2", "0.9..1.2", "a..0.1"] {
        let o = usview()
            .args([
                "acquire",
                "--robot-sim",
                "--heart-rate",
                "72",
                "--gate",
                "window",
                "--gate-phases",
                bad,
            ])
            .output()
            .unwrap();
        assert!(!o.status.success(), "{bad} accepted");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("--gate-phases"), "{bad}: {err}");
    }
}

/// A loaded NIfTI volume beats too: it is taken as end-diastole and animated by
/// `volume::deform` with the typical normal heart; without the flag it is the still volume.
#[test]
fn a_loaded_volume_beats() {
    let dir = tempfile::tempdir().unwrap();
    let volumes = dir.path().join("volumes");
    std::fs::create_dir(&volumes).unwrap();
    let nii = volumes.join("heart.nii.gz");
    ok(usview().args(["phantom", "--seed", "3", "--spacing-mm", "2", "--out", s(&nii)]));
    // simulate: sample k at the phase of k / 10 s, sample 0 the still volume
    let (still_sim, beat_sim) = (dir.path().join("s.mcap"), dir.path().join("b.mcap"));
    let sim = |out: &Path, extra: &[&str]| {
        ok(usview()
            .args(["simulate", "--volumes", s(&volumes), "--views", "a4c", "--count", "6"])
            .args(["--size", "64", "--seed", "3", "--out", s(out)])
            .args(extra));
        read_frames(out).unwrap().1
    };
    let (fs, fb) = (sim(&still_sim, &[]), sim(&beat_sim, &["--heart-rate", "72"]));
    assert_eq!(fb[0].labels, fs[0].labels);
    assert_eq!(fb[0].sample.as_ref().unwrap().cardiac_phase, Some(0.0));
    let differ = (1..6).filter(|&k| fb[k].labels != fs[k].labels).count();
    assert!(differ >= 4, "only {differ} of 5 samples show another phase");
    let run = |name: &str, extra: &[&str]| -> (serde_json::Value, Vec<usview::logs::DatasetFrame>) {
        let (out, json) = (
            dir.path().join(format!("{name}.mcap")),
            dir.path().join(format!("{name}.json")),
        );
        ok(usview()
            .args([
                "acquire",
                "--robot-sim",
                "--perception",
                "labels",
                "--volume",
                s(&nii),
                "--image-size",
                "64",
                "--scene-cell-mm",
                "8",
                "--episodes",
                "1",
                "--start-mix",
                "spec",
                "--weights",
            ])
            .arg(agent())
            .args(["--out", s(&out), "--json", s(&json)])
            .args(extra));
        let j = serde_json::from_slice(&std::fs::read(json).unwrap()).unwrap();
        (j, read_frames(&out).unwrap().1)
    };
    let (still, sf) = run("still", &[]);
    assert!(still["setup"]["heart_rate_bpm"].is_null());
    assert!(sf.iter().all(|f| f.sample.as_ref().unwrap().cardiac_phase.is_none()));
    let (beating, bf) = run("beating", &["--heart-rate", "72", "--gate", "none"]);
    assert_eq!(beating["setup"]["heart_rate_bpm"], 72.0);
    assert!(beating["setup"]["anatomy"]
        .as_str()
        .unwrap()
        .contains("beating at 72 bpm"));
    // the frames carry several phases of the beat, and the labels move with them
    let phases: Vec<f64> = bf
        .iter()
        .map(|f| f.sample.as_ref().unwrap().cardiac_phase.unwrap())
        .collect();
    let mut distinct = phases.clone();
    distinct.sort_by(f64::total_cmp);
    distinct.dedup();
    assert!(distinct.len() > 3, "{phases:?}");
    assert!(
        phases.iter().any(|&p| (0.15..0.6).contains(&p)),
        "no systolic frame: {phases:?}"
    );
    let labels: std::collections::BTreeSet<&[u8]> =
        bf.iter().map(|f| f.labels.as_deref().expect("label maps")).collect();
    assert!(labels.len() > 3, "only {} distinct label maps", labels.len());
    // a volume the deformation cannot animate: a one-line error
    let lv_only = dir.path().join("lv.nii.gz");
    let mut v = usview::volume::load_label_nifti(&nii).unwrap();
    for c in v.data.iter_mut() {
        if *c != usview::anatomy::code::LV {
            *c = 0;
        }
    }
    usview::volume::save_label_nifti(&v, &lv_only).unwrap();
    let o = usview()
        .args(["acquire", "--robot-sim", "--perception", "labels", "--heart-rate", "72"])
        .args(["--volume", s(&lv_only), "--weights"])
        .arg(agent())
        .args(["--out", s(&dir.path().join("lv.mcap"))])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no RV voxels"), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
}
