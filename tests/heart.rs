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
        assert!(psi >= 0.9 - 1e-9 || psi < 0.05 + 1e-9, "a frame at phase {psi}");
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
    // a loaded volume cannot beat: a clear error
    let o = usview()
        .args(["acquire", "--robot-sim", "--heart-rate", "72", "--volume", "x.nii.gz"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("phantoms"));
}
