//! The closed loop by behaviour: with the ideal robot and labels perception it reproduces
//! `eval-rl`'s episodes; `usview acquire` writes a run MCAP that the PyPI `mcap` readers decode
//! (tests/data/read_run.py) and that `usview replay` summarises, re-checks and draws, also when cut
//! short; refused commands are logged; Ctrl-C finishes the file and the summary. Tiny phantoms
//! (2 mm voxels), small images and short horizons keep it fast.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use usview::acquire::replay::{check_run, json_close, scan_run};
use usview::acquire::{
    ClosedLoop, EpisodeSpec, LabelsPerception, LoopSettings, Perception, PerceptionKind, RenderSource, RunLogger,
    SegPerception, SimRobot, SimRobotConfig, StopCheck, StopReason,
};
use usview::anatomy::Priors;
use usview::logs::{LogWriter, UsviewMetadata};
use usview::mdp::{phantom_volumes, EnvVolume};
use usview::mdp::{EnvConfig, InitMode};
use usview::rl::{self, AgentConfig, DqnPolicy, EvalSet, QAgent, QNetConfig, TrainedInfo};
use usview::sim::{RenderConfig, HOLD};
use usview::volume::phantom::PhantomConfig;
use usview::volume::reference::ReferenceConfig;

mod common;
use common::usview;

const SEEDS: [u64; 2] = [106, 107];

fn priors() -> Priors {
    Priors::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/priors-a4c.toml")).expect("shipped priors")
}

fn env_cfg(image_size: usize, horizon: usize) -> EnvConfig {
    EnvConfig {
        image_size,
        horizon,
        ..Default::default()
    }
}

fn volumes() -> Arc<[EnvVolume]> {
    let pc = PhantomConfig {
        spacing_mm: 2.0,
        ..Default::default()
    };
    phantom_volumes(&SEEDS, &pc, &ReferenceConfig::default())
        .expect("phantoms")
        .into()
}

/// An untrained agent (fixed libtorch seed) saved with its config, as `train-rl` would.
fn tiny_agent(dir: &Path, env: &EnvConfig) -> (PathBuf, QAgent, AgentConfig) {
    tch::manual_seed(7);
    let net = QNetConfig {
        hidden: vec![16],
        history: 1,
        ..Default::default()
    };
    let agent = QAgent::new(rl::obs_dim(net.history), &net);
    let cfg = AgentConfig::new(&net, env, &priors(), TrainedInfo::default());
    let path = dir.join("agent.safetensors");
    rl::save_agent(&agent, &cfg, &path).expect("save agent");
    let (agent, cfg) = rl::load_agent(&path).expect("load agent");
    (path, agent, cfg)
}

fn specs(set: &EvalSet, vols: &[EnvVolume]) -> Vec<EpisodeSpec> {
    set.initials
        .iter()
        .enumerate()
        .map(|(i, init)| {
            let v = &vols[init.volume];
            EpisodeSpec {
                episode: i,
                volume: v.name.clone(),
                phantom_seed: v.phantom_seed,
                initial: init.pose,
                window_normal: v.reference.pose.axis(2),
                reference: Some(v.reference.pose),
                render_seed: i as u64,
                scene: None,
                start_level: None,
            }
        })
        .collect()
}

/// Episodes of `set` through the closed loop with labels perception and a simulated robot,
/// logged to `path`; the loop's settings and the episode records.
#[allow(clippy::too_many_arguments)]
fn labels_run(
    agent: &QAgent,
    cfg: &AgentConfig,
    weights: &Path,
    set: &EvalSet,
    vols: &Arc<[EnvVolume]>,
    robot: SimRobotConfig,
    stop_check: StopCheck,
    assume_lv_px: Option<f64>,
    path: &Path,
) -> (LoopSettings, Vec<usview::acquire::EpisodeRecord>) {
    let robot = SimRobot::new(robot, usview::util::rng(0, 0)).unwrap();
    let source = RenderSource::new(cfg.env.geometry(), RenderConfig::default(), vols.clone()).unwrap();
    let settings = LoopSettings {
        env: cfg.env,
        priors: cfg.priors.clone(),
        special_case: false,
        stop_check,
        assume_lv_px,
    };
    let config = serde_json::json!({"weights": weights, "perception": "labels", "agent": cfg});
    let meta = UsviewMetadata::new("acquire", cfg.env.geometry(), config);
    let logger = RunLogger::spawn(LogWriter::create(path, &meta).unwrap()).unwrap();
    let mut lp = ClosedLoop::new(
        robot,
        source,
        Box::new(LabelsPerception),
        agent,
        settings.clone(),
        Some(logger),
    )
    .unwrap();
    let mut records = Vec::new();
    for spec in specs(set, vols) {
        lp.source.select(set.initials[spec.episode].volume, 1).unwrap();
        records.push(lp.run_episode(&spec).unwrap().unwrap());
    }
    lp.finish_log().unwrap();
    (settings, records)
}

#[test]
fn ideal_closed_loop_reproduces_eval_rl() {
    let dir = tempfile::tempdir().unwrap();
    let env = env_cfg(64, 12);
    let (_, agent, cfg) = tiny_agent(dir.path(), &env);
    let vols = volumes();
    let mut set = EvalSet::new(
        vols.clone(),
        Arc::new(cfg.priors.clone()),
        &cfg.env,
        InitMode::PhantomLike,
        4,
        3,
    )
    .expect("eval set");
    let expected = set.run(&mut DqnPolicy::new(&agent)).expect("eval-rl episodes");

    let robot = SimRobot::new(
        SimRobotConfig {
            max_tilt_deg: 180.0,
            ..SimRobotConfig::ideal()
        },
        usview::util::rng(0, 0),
    )
    .unwrap();
    let source = RenderSource::new(cfg.env.geometry(), RenderConfig::default(), vols.clone()).unwrap();
    let settings = LoopSettings {
        env: cfg.env,
        priors: cfg.priors.clone(),
        special_case: false,
        stop_check: Default::default(),
        assume_lv_px: None,
    };
    let mut lp = ClosedLoop::new(robot, source, Box::new(LabelsPerception), &agent, settings, None).unwrap();
    for (spec, want) in specs(&set, &vols).iter().zip(&expected) {
        lp.source
            .select(set.initials[spec.episode].volume, spec.render_seed)
            .unwrap();
        let got = lp.run_episode(spec).unwrap().expect("not interrupted");
        assert_eq!(got.steps, want.steps, "episode {}", spec.episode);
        assert_eq!(got.success, want.success, "episode {}", spec.episode);
        assert_eq!(got.deviation_level, want.level, "episode {}", spec.episode);
        assert_eq!(
            got.stop == usview::acquire::StopReason::Holds,
            want.stopped,
            "episode {}",
            spec.episode
        );
        let pe = got.plane_error_deg.unwrap();
        assert!(
            (pe - want.plane_error_deg).abs() < 1e-9,
            "episode {}: {pe} vs {}",
            spec.episode,
            want.plane_error_deg
        );
        assert!((got.episode_return - want.episode_return).abs() < 1e-9);
    }
}

#[test]
fn refused_commands_are_logged_and_the_run_rechecks() {
    let dir = tempfile::tempdir().unwrap();
    let env = env_cfg(64, 8);
    let (weights, agent, cfg) = tiny_agent(dir.path(), &env);
    let vols = volumes();
    let set = EvalSet::new(
        vols.clone(),
        Arc::new(cfg.priors.clone()),
        &cfg.env,
        InitMode::Apex,
        2,
        0,
    )
    .unwrap();
    // A cone narrower than every initial tilt: moves that do not bring the beam inside are refused.
    let robot_cfg = SimRobotConfig {
        max_tilt_deg: 0.5,
        ..SimRobotConfig::ideal()
    };
    let path = dir.path().join("run.mcap");
    let (settings, records) = labels_run(
        &agent,
        &cfg,
        &weights,
        &set,
        &vols,
        robot_cfg,
        StopCheck::None,
        None,
        &path,
    );
    let refused: usize = records.iter().map(|r| r.refused).sum();
    assert!(refused > 0, "no command refused with a 0.5 deg cone");

    let log = scan_run(&path, |_| Ok(())).unwrap();
    assert!(log.truncation.is_none());
    // Equal up to the last bit of JSON float parsing.
    let (a, b) = (
        serde_json::to_value(&log.episodes).unwrap(),
        serde_json::to_value(&records).unwrap(),
    );
    assert!(json_close(&a, &b), "{a}\n{b}");
    assert_eq!(
        log.log_lines
            .iter()
            .filter(|l| l.contains("refused") && l.contains("max_tilt_deg"))
            .count(),
        refused
    );
    assert_eq!(log.frames as usize, records.iter().map(|r| r.frames).sum::<usize>());
    assert!(log.steps.iter().filter(|s| s.refused.is_some()).count() == refused);

    // A run is also a dataset: frames of image, ground-truth labels and pose.
    let (_, frames) = usview::logs::read_frames(&path).unwrap();
    assert_eq!(frames.len() as u64, log.frames);
    assert!(frames.iter().all(|f| f.labels.is_some() && f.pose.is_some()));
    assert_eq!(frames[0].view, Some(usview::logs::ViewKind::Acquired));

    let (_, report) = check_run(&path, &agent, &settings, &mut LabelsPerception).unwrap();
    assert!(report.ok(), "{:?}", report.mismatches);
    assert_eq!(report.actions, records.iter().map(|r| r.steps).sum::<usize>());
    assert_eq!(report.max_state_diff, 0.0);
}

#[test]
fn seg_perception_runs_the_model_in_the_loop_and_rechecks() {
    let dir = tempfile::tempdir().unwrap();
    let env = env_cfg(64, 5);
    let (weights, agent, cfg) = tiny_agent(dir.path(), &env);
    // An untrained YOLO11n-seg at 64 px: the plumbing, not the accuracy. One intra-op thread:
    // on a loaded 2-core machine a second one mostly waits.
    tch::set_num_threads(1);
    tch::manual_seed(3);
    let seg_cfg = usview::seg::SegModelConfig::n(7).with_imgsz(64);
    let vs = tch::nn::VarStore::new(tch::Device::Cpu);
    let _model = usview::seg::YoloSeg::new(&vs.root(), &seg_cfg);
    let seg_weights = dir.path().join("seg.safetensors");
    usview::seg::save_atomic(&vs, &seg_weights).unwrap();
    std::fs::write(
        seg_weights.with_extension("toml"),
        toml::to_string(&serde_json::json!({"model": seg_cfg})).unwrap(),
    )
    .unwrap();
    let vols = volumes();
    let set = EvalSet::new(
        vols.clone(),
        Arc::new(cfg.priors.clone()),
        &cfg.env,
        InitMode::PhantomLike,
        2,
        0,
    )
    .unwrap();
    let robot = SimRobot::new(SimRobotConfig::default(), usview::util::rng(0, 0)).unwrap();
    let source = RenderSource::new(cfg.env.geometry(), RenderConfig::default(), vols.clone()).unwrap();
    let settings = LoopSettings {
        env: cfg.env,
        priors: cfg.priors.clone(),
        special_case: false,
        stop_check: Default::default(),
        assume_lv_px: None,
    };
    let perception = SegPerception::load(&seg_weights, tch::Device::Cpu, usview::seg::Precision::Auto).unwrap();
    assert_eq!(perception.kind(), PerceptionKind::Seg);
    // `auto` names the path it took, one of this machine's candidates, and the run logs it
    let auto_path = perception.auto_path().expect("loaded at auto");
    assert!(
        usview::seg::auto::candidates(tch::Device::Cpu)
            .iter()
            .any(|p| p.name == auto_path),
        "{auto_path}"
    );

    let path = dir.path().join("run.mcap");
    let config =
        serde_json::json!({"weights": weights, "perception": "seg", "seg_weights": seg_weights, "agent": &cfg});
    let meta = UsviewMetadata::new("acquire", cfg.env.geometry(), config);
    let logger = RunLogger::spawn(LogWriter::create(&path, &meta).unwrap()).unwrap();
    let mut lp = ClosedLoop::new(
        robot,
        source,
        Box::new(perception),
        &agent,
        settings.clone(),
        Some(logger),
    )
    .unwrap();
    let mut frames = 0;
    for spec in specs(&set, &vols) {
        lp.source.select(set.initials[spec.episode].volume, 5).unwrap();
        frames += lp.run_episode(&spec).unwrap().unwrap().frames;
    }
    lp.finish_log().unwrap();
    // as `replay --check` reloads an `auto` run: in the path it logged
    let logged = usview::seg::auto::FastPath::named(auto_path, tch::Device::Cpu).unwrap();
    let mut again = SegPerception::load_in_path(&seg_weights, tch::Device::Cpu, logged).unwrap();
    let (log, report) = check_run(&path, &agent, &settings, &mut again).unwrap();
    assert_eq!(log.perception(), Some(PerceptionKind::Seg));
    assert_eq!(report.frames, frames);
    assert!(report.ok(), "{:?}", report.mismatches);
    assert!(report.max_state_diff < 1e-6 && report.max_q_diff < 1e-5, "{report:?}");
}

fn acquire_args(weights: &Path, out: &Path, episodes: usize) -> Vec<String> {
    [
        "acquire",
        "--robot-sim",
        "--perception",
        "labels",
        "--phantom-seeds",
        "106,107",
        "--spacing-mm",
        "2",
        "--image-size",
        "96",
        "--scene-cell-mm",
        "8",
        "--threads",
        "1",
        "--episodes",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([episodes.to_string(), "--weights".into(), weights.display().to_string()])
    .chain(["--out".into(), out.display().to_string()])
    .collect()
}

#[test]
fn acquire_writes_a_run_that_python_and_replay_read() {
    let dir = tempfile::tempdir().unwrap();
    let (weights, _, _) = tiny_agent(dir.path(), &env_cfg(64, 6));
    let run = dir.path().join("run.mcap");
    let json = dir.path().join("run.json");
    let out = usview()
        .args(acquire_args(&weights, &run, 2))
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "acquire failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for needle in ["deviation", "overall", "plane error", "loop rate"] {
        assert!(stdout.contains(needle), "{needle} missing from:\n{stdout}");
    }
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    for key in [
        "success_rate",
        "mean_steps",
        "mean_time_s",
        "loop_hz",
        "by_level",
        "plane_error_deg",
    ] {
        assert!(j.get(key).is_some(), "{key} missing from the JSON");
    }
    assert_eq!(j["episodes"], 2);
    assert!(j["loop_hz"].as_f64().unwrap() > 0.0);
    // the paper's mix (the default): each episode reports the level its start was drawn for, in
    // the stratified order
    let levels: Vec<&str> = j["episode_results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["deviation_level"].as_str().unwrap())
        .collect();
    let drawn: Vec<&str> = rl::stratified_levels(2, &rl::PAPER_TRIAL_LEVELS)
        .iter()
        .map(|l| l.name())
        .collect();
    assert_eq!(levels, drawn);
    // ideal perception assumes no LV by default, and the run logs the resolved value
    let log = scan_run(&run, |_| Ok(())).unwrap();
    assert_eq!(log.meta.config["args"]["assume_lv_px"], 0.0);
    assert_eq!(log.assume_lv_px(), None);
    let frames: u64 = j["episode_results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["frames"].as_u64().unwrap())
        .sum();

    // Independent reader: PyPI mcap + mcap-protobuf-support.
    let python = usview::util::python();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/read_run.py");
    let py = Command::new(&python)
        .arg(&script)
        .arg(&run)
        .output()
        .expect("run read_run.py");
    assert!(
        py.status.success(),
        "read_run.py ({python}) failed:\n{}",
        String::from_utf8_lossy(&py.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&py.stdout).expect("JSON from read_run.py");
    for topic in [
        "/us/image",
        "/us/labels",
        "/seg/annotations",
        "/anatomy/features",
        "/rl/step",
        "/probe/pose",
    ] {
        assert_eq!(v["counts"][topic].as_u64(), Some(frames), "{topic}");
    }
    assert_eq!(v["counts"]["/tf"].as_u64(), Some(2 * frames));
    assert_eq!(v["counts"]["/scene"].as_u64(), Some(frames));
    assert_eq!(v["counts"]["/episode"].as_u64(), Some(2));
    assert_eq!(v["schemas"]["/scene"], "foxglove.SceneUpdate");
    assert_eq!(v["schemas"]["/seg/annotations"], "foxglove.ImageAnnotations");
    assert_eq!(v["schemas"]["/rl/step"], "usview.RlStep");
    assert_eq!(v["command"], "acquire");
    assert_eq!(v["frames_aligned"], true);
    assert!(v["outlines"].as_u64().unwrap() > 0);
    assert!(v["heart_triangles"].as_u64().unwrap() > 100);
    for id in ["heart", "probe", "reference-a4c"] {
        assert!(
            v["scene_ids"].as_array().unwrap().iter().any(|s| s == id),
            "scene entity {id}"
        );
    }
    assert!(v["tf_pairs"]
        .as_array()
        .unwrap()
        .iter()
        .any(|p| p[0] == "world" && p[1] == "probe"));
    assert_eq!(v["image_sizes"][0], serde_json::json!([96, 96, "mono8"]));
    assert_eq!(v["first_step"]["q_values"].as_array().unwrap().len(), 7);
    assert_eq!(v["actions"]["None"].as_u64(), Some(2), "one stop frame per episode");

    // replay: table, check, figure.
    let fig = dir.path().join("fig.png");
    let rj = dir.path().join("replay.json");
    let out = usview()
        .arg("replay")
        .arg(&run)
        .arg("--check")
        .arg("--report")
        .arg(&fig)
        .arg("--json")
        .arg(&rj)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "replay failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("overall") && stdout.contains("0 differ"), "{stdout}");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&rj).unwrap()).unwrap();
    assert_eq!(r["check"]["ok"], true);
    assert_eq!(r["success_rate"], j["success_rate"]);
    assert_eq!(r["mean_steps"], j["mean_steps"]);
    let png = image::open(&fig).expect("report PNG");
    assert!(png.width() > 400 && png.height() > 400);

    // Cut short: the first 60 % of the bytes.
    let bytes = std::fs::read(&run).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let out = usview().arg("replay").arg(&cut).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "replay of a cut file failed:\n{stderr}");
    assert!(stderr.contains("cut short") && stderr.contains("recovered"), "{stderr}");
    let log = scan_run(&cut, |_| Ok(())).unwrap();
    let t = log.truncation.expect("truncation reported");
    assert!(t.messages_recovered > 0 && (log.frames as u64) < frames);
}

#[test]
fn ctrl_c_finishes_the_log_and_the_summary() {
    let dir = tempfile::tempdir().unwrap();
    let (weights, _, _) = tiny_agent(dir.path(), &env_cfg(64, 100));
    let run = dir.path().join("run.mcap");
    let mut child = usview()
        .args(acquire_args(&weights, &run, 50))
        .args(["--latency-ms", "20"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let mut seen = Vec::new();
    for line in lines.by_ref() {
        let line = line.unwrap();
        let started = line.starts_with("acquire: agent");
        seen.push(line);
        if started {
            break;
        }
    }
    std::thread::sleep(std::time::Duration::from_millis(700));
    let kill = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    seen.extend(lines.map(|l| l.unwrap()));
    let status = child.wait().unwrap();
    let text = seen.join("\n");
    assert_eq!(status.code(), Some(130), "{text}");
    assert!(text.contains("overall") && text.contains("run log"), "{text}");
    let log = scan_run(&run, |_| Ok(())).unwrap();
    assert!(log.truncation.is_none(), "the file was finished: {:?}", log.truncation);
    assert!(
        log.log_lines.iter().any(|l| l.contains("interrupted")),
        "{:?}",
        log.log_lines
    );
}

/// Timing of the segmenter's forward pass in fp32 and bf16 on one thread (not a test: run with
/// `USVIEW_SEG_WEIGHTS=runs/seg-n-256/best.safetensors cargo test --release --test acquire -- --ignored seg_forward --nocapture`).
#[test]
#[ignore]
fn seg_forward_fp32_vs_bf16() {
    let Ok(w) = std::env::var("USVIEW_SEG_WEIGHTS") else {
        return;
    };
    tch::set_num_threads(1);
    let mut m = usview::seg::LoadedModel::load(Path::new(&w), tch::Device::Cpu).unwrap();
    let s = m.config.imgsz as i64;
    let x = tch::Tensor::rand([1, 3, s, s], (tch::Kind::Float, tch::Device::Cpu));
    let time = |m: &usview::seg::LoadedModel, x: &tch::Tensor| {
        for _ in 0..3 {
            let _ = tch::no_grad(|| m.model.forward_t(x, false));
        }
        let t = std::time::Instant::now();
        for _ in 0..10 {
            let _ = tch::no_grad(|| m.model.forward_t(x, false));
        }
        t.elapsed().as_secs_f64() * 100.0
    };
    let cl = |t: &tch::Tensor| t.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2]);
    let fp32 = time(&m, &x);
    let fp32_cl_in = time(&m, &cl(&x));
    m.vs.bfloat16();
    let xb = x.to_kind(tch::Kind::BFloat16);
    let bf16 = time(&m, &xb);
    let bf16_cl_in = time(&m, &cl(&xb));
    for (_, mut v) in m.vs.variables() {
        if v.dim() == 4 {
            let c = cl(&v);
            tch::no_grad(|| v.set_data(&c));
        }
    }
    let bf16_cl = time(&m, &cl(&xb));
    println!(
        "seg forward {s}x{s}, 1 thread: fp32 {fp32:.1} ms (channels-last input {fp32_cl_in:.1}), bf16 {bf16:.1} ms \
         (channels-last input {bf16_cl_in:.1}, input and weights {bf16_cl:.1})"
    );
}

/// Make `agent` choose `action` on every state (its Q-value biased far above the others).
fn always_choose(agent: &QAgent, action: u8) {
    tch::no_grad(|| {
        let mut vars = agent.vs.variables();
        let bias = vars.get_mut("head.bias").expect("head.bias");
        let _ = bias.narrow(0, i64::from(action), 1).fill_(100.0);
    });
}

#[test]
fn perceived_stop_check_refuses_holds_off_view_and_replay_rechecks_it() {
    let dir = tempfile::tempdir().unwrap();
    let env = env_cfg(64, 8);
    let (weights, agent, cfg) = tiny_agent(dir.path(), &env);
    // An agent that always wants to hold: only the stop check can make it move.
    always_choose(&agent, HOLD.0);
    let vols = volumes();
    let set = EvalSet::new(
        vols.clone(),
        Arc::new(cfg.priors.clone()),
        &cfg.env,
        InitMode::Apex,
        3,
        0,
    )
    .unwrap();
    let run = |check: StopCheck, path: &Path| {
        labels_run(
            &agent,
            &cfg,
            &weights,
            &set,
            &vols,
            SimRobotConfig::ideal(),
            check,
            None,
            path,
        )
    };
    let (plain, checked) = (dir.path().join("plain.mcap"), dir.path().join("checked.mcap"));
    let (_, records) = run(StopCheck::None, &plain);
    // the paper's rule: K holds from the first frame
    assert!(records
        .iter()
        .all(|r| r.stop == StopReason::Holds && r.steps == cfg.env.stop_holds));
    let (settings, records) = run(StopCheck::Perceived, &checked);
    let log = scan_run(&checked, |_| Ok(())).unwrap();
    let vetoed: Vec<_> = log.steps.iter().filter(|s| s.hold_vetoed).collect();
    assert!(!vetoed.is_empty(), "no hold was refused off view");
    assert!(vetoed.iter().all(|s| s.action.is_some_and(|a| a != HOLD.0)));
    for r in &records {
        // an episode only stops by holds on a view it perceives as acquired
        assert!(r.stop == StopReason::Horizon || r.perceived_success, "{r:?}");
    }
    let (_, report) = check_run(&checked, &agent, &settings, &mut LabelsPerception).unwrap();
    assert!(report.ok(), "{:?}", report.mismatches);
    // replay applies the rule the run logged: without it, the vetoed holds disagree
    let plain_settings = LoopSettings {
        stop_check: StopCheck::None,
        ..settings
    };
    let (_, report) = check_run(&checked, &agent, &plain_settings, &mut LabelsPerception).unwrap();
    assert_eq!(report.mismatches.len(), vetoed.len());
}

#[test]
fn an_assumed_lv_sliver_changes_the_state_where_the_rv_shows_alone_and_replay_rechecks_it() {
    let dir = tempfile::tempdir().unwrap();
    let env = env_cfg(64, 16);
    let (weights, agent, cfg) = tiny_agent(dir.path(), &env);
    // An agent that always tilts +rx: the sweep takes the heart out of the view one chamber after
    // the other, whatever the training made of the tiny network.
    always_choose(&agent, 0);
    let vols = volumes();
    let set = EvalSet::new(
        vols.clone(),
        Arc::new(cfg.priors.clone()),
        &cfg.env,
        InitMode::PhantomLike,
        6,
        3,
    )
    .unwrap();
    let path = dir.path().join("assumed.mcap");
    let robot = SimRobotConfig {
        max_tilt_deg: 180.0,
        ..SimRobotConfig::ideal()
    };
    let px = 100.0;
    let (settings, _) = labels_run(
        &agent,
        &cfg,
        &weights,
        &set,
        &vols,
        robot,
        StopCheck::None,
        Some(px),
        &path,
    );
    let mut assumed = 0;
    let area = (px * cfg.env.geometry().area_scale()).ceil() as u64;
    scan_run(&path, |f| {
        let features = f.features.as_ref().expect("features logged");
        let rv_alone = features.visible.iter().any(|v| v == "RV") && features.areas["LV"] < area;
        if features.lv_assumed {
            assumed += 1;
            assert!(features.visible.iter().any(|v| v == "LV"), "{features:?}");
            assert!(!features.theta.contains_key("LV") && !features.dtheta.contains_key("LV-RV"));
            assert!((features.alphas["LV"] - 1.0).abs() < 1e-12);
        } else {
            assert!(!rv_alone || features.visible.iter().any(|v| v == "LV"), "{features:?}");
        }
        Ok(())
    })
    .unwrap();
    assert!(assumed > 0, "no frame showed the RV without the LV");
    let (_, report) = check_run(&path, &agent, &settings, &mut LabelsPerception).unwrap();
    assert!(report.ok(), "{:?}", report.mismatches);
    // without the assumption the states of those frames differ
    let plain = LoopSettings {
        assume_lv_px: None,
        ..settings
    };
    let (_, report) = check_run(&path, &agent, &plain, &mut LabelsPerception).unwrap();
    assert!(report.max_state_diff > 0.5, "{}", report.max_state_diff);
}
