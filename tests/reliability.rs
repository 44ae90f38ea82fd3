//! A trusted tool under bad input and faults (docs/reliability.md): every class of failure found
//! by the audit of issue 15, its example and a variant, through the command line. No command
//! panics; outputs never overwrite inputs; damaged weights are refused; MCAPs are written under a
//! temporary name; earlier runs are not replaced; SIGTERM is Ctrl-C; damaged chunks are skipped;
//! flags are bounded; write failures are reported; lenient inputs are refused or read as nibabel
//! reads them. Tiny phantoms (2 mm voxels), 64-96 px frames, the shipped agent.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

mod common;
use common::{agent, root, s, usview};

fn run(args: &[&str]) -> Output {
    usview().args(args).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A command that must fail with one clear line: exit 1 (not a panic's 101 or a signal), one
/// `usview: error:` line containing `needle`, no backtrace.
fn fails_with(o: &Output, needle: &str) {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(1), "exit status {:?}; stderr:\n{err}", o.status);
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("usview: error:")).collect();
    assert_eq!(lines.len(), 1, "one error line expected:\n{err}");
    assert!(lines[0].contains(needle), "{needle:?} not in {:?}", lines[0]);
    assert!(!err.contains("panicked") && !err.contains("stack backtrace"), "{err}");
}

fn ok(o: &Output) -> String {
    assert!(
        o.status.success(),
        "failed {:?}:\n{}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        stderr(o)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// `acquire` arguments on tiny phantoms with the shipped agent.
fn acquire(extra: &[&str]) -> Vec<String> {
    let mut v = acquire_base(extra);
    v.extend(["--weights".to_string(), s(&agent()).to_string()]);
    v
}

/// `acquire` arguments on tiny phantoms without `--weights`.
fn acquire_base(extra: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = [
        "acquire",
        "--robot-sim",
        "--phantom-seeds",
        "106",
        "--spacing-mm",
        "2",
        "--scene-cell-mm",
        "8",
        "--start-mix",
        "spec",
    ]
    .iter()
    .map(|a| a.to_string())
    .collect();
    v.extend(extra.iter().map(|a| a.to_string()));
    v
}

fn simulate(out: &Path, count: usize, seed: u64) -> Output {
    usview()
        .args([
            "simulate",
            "--phantom-seeds",
            "1,2",
            "--views",
            "near-a4c",
            "--count",
            &count.to_string(),
            "--size",
            "64",
            "--spacing-mm",
            "2",
            "--seed",
            &seed.to_string(),
            "--flush-every",
            "6",
            "--out",
            s(out),
        ])
        .output()
        .unwrap()
}

/// An untrained YOLO11n-seg at 64 px (it detects nothing above the loop's confidence).
fn untrained_segmenter(dir: &Path) -> PathBuf {
    let cfg = usview::seg::SegModelConfig::n(7).with_imgsz(64);
    let vs = usview::util::with_torch_seed(3, || {
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let _model = usview::seg::YoloSeg::new(&vs.root(), &cfg);
        vs
    });
    let w = dir.join("seg.safetensors");
    usview::seg::save_atomic(&vs, &w).unwrap();
    std::fs::write(
        w.with_extension("toml"),
        toml::to_string(&serde_json::json!({ "model": cfg })).unwrap(),
    )
    .unwrap();
    w
}

/// Class 1: zero detections at an image size other than the model's (the crash of
/// `Letterbox::masks_to_source`), in the loop and in `replay --check`.
#[test]
fn no_detections_at_another_image_size_is_not_a_crash() {
    let dir = tempfile::tempdir().unwrap();
    let seg = untrained_segmenter(dir.path());
    for size in ["96", "128"] {
        let out = dir.path().join(format!("run-{size}.mcap"));
        let o = usview()
            .args(acquire(&[
                "--perception",
                "seg",
                "--seg-weights",
                s(&seg),
                "--episodes",
                "1",
                "--image-size",
                size,
                "--out",
                s(&out),
            ]))
            .output()
            .unwrap();
        ok(&o);
        // replay --check runs the model again on the logged frames
        ok(&run(&["replay", s(&out), "--check"]));
    }
}

/// `--threads auto` (the default) times the segmenter at 1 thread and at one per core, keeps the
/// count its rule picks and reports both timings; a count given is used as given, untimed. The
/// frames follow the segmenter's input size unless `--image-size` is given.
#[test]
fn threads_auto_times_the_segmenter_and_reports_its_choice() {
    let dir = tempfile::tempdir().unwrap();
    let seg = untrained_segmenter(dir.path());
    let cores = tch::get_num_threads().max(1) as usize;
    let setup = |flags: &[&str], name: &str| {
        let json = dir.path().join(format!("{name}.json"));
        let mut extra = vec!["--perception", "seg", "--seg-weights", s(&seg), "--episodes", "1"];
        let out = dir.path().join(format!("{name}.mcap"));
        extra.extend(["--json", s(&json), "--out", s(&out)]);
        extra.extend(flags);
        ok(&usview().args(acquire(&extra)).output().unwrap());
        let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        j["setup"].clone()
    };
    // no --image-size: the frames are rendered at the segmenter's input size
    let auto = setup(&[], "auto");
    assert_eq!(auto["image_size"], 64, "{auto}");
    let chosen = auto["threads"].as_u64().unwrap() as usize;
    if cores > 1 {
        let c = &auto["threads_auto"];
        let (one, many) = (c["one_ms"].as_f64().unwrap(), c["many_ms"].as_f64().unwrap());
        assert!(one > 0.0 && many > 0.0, "{c}");
        assert_eq!(c["many"].as_u64().unwrap() as usize, cores.min(4), "{c}");
        assert_eq!(chosen, usview::acquire::choose_threads(one, many, cores.min(4)), "{c}");
        assert_eq!(c["chosen"].as_u64().unwrap() as usize, chosen);
    } else {
        assert!(auto["threads_auto"].is_null(), "one core: nothing to choose from");
        assert_eq!(chosen, 1);
    }
    assert!(auto["threads_rechecks"].is_array(), "{auto}");
    let fixed = setup(&["--threads", "1", "--image-size", "96"], "fixed");
    assert_eq!(fixed["image_size"], 96, "{fixed}");
    assert_eq!(fixed["threads"], 1);
    assert!(fixed["threads_auto"].is_null(), "{fixed}");
    let o = usview()
        .args(acquire(&["--episodes", "1", "--threads", "many"]))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "a usage error: {}", stderr(&o));
    assert!(stderr(&o).contains("expected `auto` or a count"), "{}", stderr(&o));
    fails_with(
        &usview()
            .args(acquire(&["--episodes", "1", "--threads", "0"]))
            .output()
            .unwrap(),
        "--threads must be in 1..=",
    );
}

/// Class 2: an output path onto an input is refused before anything is written (symlinks too).
#[test]
fn outputs_never_overwrite_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data.mcap");
    ok(&simulate(&data, 6, 1));
    let before = std::fs::read(&data).unwrap();
    // fit-priors --out onto its --data
    fails_with(
        &run(&["fit-priors", "--data", s(&data), "--all-views", "--out", s(&data)]),
        "is also an input",
    );
    // the same through a symbolic link
    let link = dir.path().join("link.mcap");
    std::os::unix::fs::symlink(&data, &link).unwrap();
    fails_with(
        &run(&["fit-priors", "--data", s(&data), "--all-views", "--out", s(&link)]),
        "is also an input",
    );
    // simulate --json onto its --out, export-yolo --json onto its --data
    fails_with(
        &run(&[
            "simulate",
            "--phantom-seeds",
            "1",
            "--views",
            "a4c",
            "--count",
            "1",
            "--size",
            "64",
            "--spacing-mm",
            "2",
            "--out",
            s(&data),
            "--json",
            s(&data),
        ]),
        "same file",
    );
    fails_with(
        &run(&[
            "export-yolo",
            "--data",
            s(&data),
            "--out",
            s(&dir.path().join("y")),
            "--json",
            s(&data),
        ]),
        "is also an input",
    );
    assert_eq!(std::fs::read(&data).unwrap(), before, "the input is untouched");
    // eval-rl --json onto the agent's weights (a copy) and onto the config beside them
    let w = dir.path().join("agent.safetensors");
    std::fs::copy(agent(), &w).unwrap();
    std::fs::copy(agent().with_extension("toml"), w.with_extension("toml")).unwrap();
    for target in [w.clone(), w.with_extension("toml")] {
        fails_with(
            &run(&["eval-rl", "--weights", s(&w), "--episodes", "1", "--json", s(&target)]),
            "is also an input",
        );
    }
    // acquire --out onto the agent, --json onto --out
    fails_with(
        &usview()
            .args(acquire_base(&["--out", s(&w), "--episodes", "1", "--weights", s(&w)]))
            .output()
            .unwrap(),
        "is also an input",
    );
    let r = dir.path().join("r.mcap");
    fails_with(
        &usview()
            .args(acquire(&["--out", s(&r), "--json", s(&r), "--episodes", "1"]))
            .output()
            .unwrap(),
        "same file",
    );
    assert_eq!(std::fs::read(&w).unwrap(), std::fs::read(agent()).unwrap());
}

/// Overwrite the first f32 of `tensor` in a safetensors file with `value`.
fn poison(path: &Path, tensor: &str, value: f32) {
    let mut bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let info = &header[tensor];
    assert_eq!(info["dtype"], "F32", "{tensor}: {info}");
    let start = 8 + n + info["data_offsets"][0].as_u64().unwrap() as usize;
    bytes[start..start + 4].copy_from_slice(&value.to_le_bytes());
    std::fs::write(path, bytes).unwrap();
}

/// Class 3: non-finite weights are refused with the tensor's name; the robot is never moved on
/// a NaN.
#[test]
fn non_finite_weights_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("agent.safetensors");
    std::fs::copy(agent(), &w).unwrap();
    std::fs::copy(agent().with_extension("toml"), w.with_extension("toml")).unwrap();
    let bytes = std::fs::read(&w).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let name = header
        .as_object()
        .unwrap()
        .keys()
        .find(|k| *k != "__metadata__")
        .unwrap()
        .clone();
    poison(&w, &name, f32::NAN);
    let out = dir.path().join("run.mcap");
    let o = usview()
        .args(acquire_base(&[
            "--episodes",
            "1",
            "--perception",
            "labels",
            "--out",
            s(&out),
        ]))
        .arg("--weights")
        .arg(&w)
        .output()
        .unwrap();
    fails_with(&o, &name);
    assert!(stderr(&o).contains("non-finite"));
    assert!(!out.exists(), "nothing was run");
    // variant: the segmenter, +infinity
    let seg = untrained_segmenter(dir.path());
    poison(&seg, "model.0.conv.weight", f32::INFINITY);
    let o = usview()
        .args(acquire(&[
            "--episodes",
            "1",
            "--perception",
            "seg",
            "--seg-weights",
            s(&seg),
        ]))
        .arg("--out")
        .arg(dir.path().join("seg-run.mcap"))
        .output()
        .unwrap();
    fails_with(&o, "model.0.conv.weight");
}

/// Class 4: two runs writing the same MCAP path each write their own temporary file; the one
/// renamed last is whole and readable, never a mixture.
#[test]
fn two_writers_of_one_path_leave_one_whole_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("same.mcap");
    // the same small dataset of a seed, written to `out`
    let simulate = |seed: u64, out: &Path| {
        let mut c = usview();
        c.args([
            "simulate",
            "--phantom-seeds",
            "1,2",
            "--views",
            "near-a4c",
            "--count",
            "40",
            "--size",
            "64",
            "--spacing-mm",
            "2",
            "--seed",
        ])
        .arg(seed.to_string())
        .arg("--out")
        .arg(out);
        c
    };
    let children: Vec<_> = (0..2)
        .map(|seed| {
            simulate(seed, &out)
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for c in children {
        let o = c.wait_with_output().unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let (_, frames) = usview::logs::read_frames(&out).unwrap();
    assert_eq!(frames.len(), 40);
    let mut r = usview::logs::DatasetReader::open(&out).unwrap();
    assert_eq!(r.by_ref().count(), 40);
    assert!(r.truncation().is_none(), "whole, with its summary");
    // the winner is one of the two runs, byte for byte
    let single = |seed: u64| {
        let p = dir.path().join(format!("single-{seed}.mcap"));
        ok(&simulate(seed, &p).output().unwrap());
        std::fs::read(&p).unwrap()
    };
    // (the metadata names the output path, so the frames are compared)
    let frames_of = |bytes: Vec<u8>| {
        let p = dir.path().join("cmp.mcap");
        std::fs::write(&p, bytes).unwrap();
        usview::logs::read_frames(&p).unwrap().1
    };
    let got = frames_of(std::fs::read(&out).unwrap());
    assert!(got == frames_of(single(0)) || got == frames_of(single(1)));
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".partial-"))
        .collect();
    assert!(leftovers.is_empty(), "no temporary file is left: {leftovers:?}");
}

/// Class 5: a training run is never replaced, and `--resume` continues only the same inputs.
#[test]
fn earlier_runs_are_not_replaced_and_resume_checks_its_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("rl.toml");
    std::fs::write(
        &cfg,
        "train_seeds = \"1\"\nval_seeds = \"2\"\n[env]\nimage_size = 32\nhorizon = 4\n[network]\nhidden = [8]\n\
         [dqn]\nbatch_size = 8\nlearning_starts = 16\nreplay_capacity = 64\n[train]\ntotal_steps = 32\nnum_envs = 2\n\
         eval_every = 32\neval_episodes = 2\ncheckpoint_every = 16\n",
    )
    .unwrap();
    let out = dir.path().join("run");
    let train = |extra: &[&str]| {
        usview()
            .args(["train-rl", "--config", s(&cfg), "--out", s(&out)])
            .args(extra)
            .output()
            .unwrap()
    };
    ok(&train(&["--priors", s(&root().join("configs/priors-a4c.toml"))]));
    let best = std::fs::read(out.join("best.safetensors")).unwrap();
    fails_with(&train(&[]), "already holds a training run");
    assert_eq!(std::fs::read(out.join("best.safetensors")).unwrap(), best);
    // --resume with other priors (fitted from the phantoms instead of the file)
    fails_with(&train(&["--resume"]), "priors differ");

    // train-seg --resume on other data
    let data = dir.path().join("seg.mcap");
    let other = dir.path().join("seg-other.mcap");
    ok(&simulate(&data, 4, 1));
    ok(&simulate(&other, 4, 2));
    let seg_cfg = dir.path().join("seg.toml");
    std::fs::write(
        &seg_cfg,
        toml::to_string(&serde_json::json!({
            "model": usview::seg::SegModelConfig::n(7).with_imgsz(64),
            "train": {"epochs": 1, "batch": 2, "nominal_batch": 2},
            "augment": {"mosaic": 0.0},
        }))
        .unwrap(),
    )
    .unwrap();
    let seg_out = dir.path().join("seg-run");
    let seg = |d: &Path, extra: &[&str]| {
        usview()
            .args([
                "train-seg",
                "--config",
                s(&seg_cfg),
                "--data",
                s(d),
                "--out",
                s(&seg_out),
                "--threads",
                "1",
            ])
            .args(extra)
            .output()
            .unwrap()
    };
    ok(&seg(&data, &[]));
    fails_with(&seg(&other, &["--resume"]), "train data differ");
    ok(&seg(&data, &["--resume"]));
}

/// Wait until `path` exists (a child has started writing), at most `secs`.
fn wait_for(path: &Path, secs: u64) {
    let t0 = std::time::Instant::now();
    while !path.exists() {
        assert!(t0.elapsed().as_secs() < secs, "{} never appeared", path.display());
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

fn signal(pid: u32, sig: &str) {
    assert!(Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .unwrap()
        .success());
}

/// Class 6: SIGTERM is handled like Ctrl-C (finished log, exit 130), and a second signal ends
/// the process cleanly (exit 130, not a crash), naming the unfinished file.
#[test]
fn sigterm_finishes_the_run_and_a_second_signal_exits_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run.mcap");
    let json = dir.path().join("run.json");
    let child = usview()
        .args(acquire(&[
            "--perception",
            "labels",
            "--episodes",
            "500",
            "--image-size",
            "64",
        ]))
        .arg("--out")
        .arg(&out)
        .arg("--json")
        .arg(&json)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // the run has started once its first frames are being written
    let pid = child.id();
    let t0 = std::time::Instant::now();
    loop {
        let partial = std::fs::read_dir(dir.path())
            .unwrap()
            .filter_map(|e| e.ok())
            .any(|e| e.file_name().to_string_lossy().contains(".partial-"));
        if partial {
            break;
        }
        assert!(t0.elapsed().as_secs() < 120, "the run never started");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    std::thread::sleep(std::time::Duration::from_millis(500));
    signal(pid, "-TERM");
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(130), "{}", stderr(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("overall"),
        "the table is printed"
    );
    let (_, frames) = usview::logs::read_frames(&out).unwrap();
    assert!(!frames.is_empty());
    let mut r = usview::logs::DatasetReader::open(&out).unwrap();
    let _ = r.by_ref().count();
    assert!(r.truncation().is_none(), "the MCAP is finished");
    assert!(json.exists(), "the JSON is written");

    // a second signal: SIGINT then SIGTERM during a training
    let run_dir = dir.path().join("rl");
    let cfg = dir.path().join("rl.toml");
    std::fs::write(
        &cfg,
        "train_seeds = \"1\"\nval_seeds = \"2\"\n[env]\nimage_size = 32\n[network]\nhidden = [8]\n\
         [train]\ntotal_steps = 100000000\nnum_envs = 2\neval_every = 100000000\n",
    )
    .unwrap();
    let child = usview()
        .args(["train-rl", "--config", s(&cfg), "--out", s(&run_dir), "--threads", "2"])
        .arg("--priors")
        .arg(root().join("configs/priors-a4c.toml"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for(&run_dir.join("config.toml"), 120);
    std::thread::sleep(std::time::Duration::from_millis(1500));
    signal(child.id(), "-INT");
    signal(child.id(), "-TERM");
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(130), "exit {:?}: {}", o.status, stderr(&o));
}

/// Flip one byte inside the compressed data of chunk `k` of a finished MCAP.
fn damage_chunk(path: &Path, k: usize) {
    let mut bytes = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let c = &summary.chunk_indexes[k];
    let at = (c.chunk_start_offset + c.chunk_length - 10) as usize;
    bytes[at] ^= 0x5a;
    std::fs::write(path, bytes).unwrap();
}

/// Class 7: a damaged chunk is skipped with a warning, every intact chunk is read, and a file
/// with nothing left is an error.
#[test]
fn damaged_chunks_are_skipped_by_every_reader() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data.mcap");
    ok(&simulate(&data, 24, 3)); // 6 messages per frame: one chunk per frame
    damage_chunk(&data, 1);
    let o = run(&[
        "fit-priors",
        "--data",
        s(&data),
        "--all-views",
        "--out",
        s(&dir.path().join("p.toml")),
    ]);
    ok(&o);
    let (_, frames) = usview::logs::read_frames(&data).unwrap();
    assert_eq!(frames.len(), 23, "all but the damaged chunk's frame");
    let o = run(&["export-yolo", "--data", s(&data), "--out", s(&dir.path().join("yolo"))]);
    assert!(ok(&o).contains("23 frames"), "{}", String::from_utf8_lossy(&o.stdout));

    // a run log: replay skips the damaged chunk and reports it
    let r = dir.path().join("run.mcap");
    ok(&usview()
        .args(acquire(&[
            "--perception",
            "labels",
            "--episodes",
            "2",
            "--image-size",
            "64",
        ]))
        .arg("--out")
        .arg(&r)
        .output()
        .unwrap());
    damage_chunk(&r, 1);
    let o = run(&["replay", s(&r)]);
    ok(&o);
    assert!(stderr(&o).contains("damaged chunk"), "{}", stderr(&o));

    // nothing intact: an error, not a success on zero frames
    let empty = dir.path().join("one.mcap");
    ok(&simulate(&empty, 1, 4));
    damage_chunk(&empty, 0);
    let o = run(&[
        "fit-priors",
        "--data",
        s(&empty),
        "--all-views",
        "--out",
        s(&dir.path().join("q.toml")),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let o = run(&["replay", s(&empty), "--check"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
}

/// Class 8: flags are bounded, and nothing succeeds vacuously.
#[test]
fn unbounded_flags_and_vacuous_success_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    fails_with(
        &usview()
            .args(acquire(&["--episodes", "1", "--threads", "100000"]))
            .output()
            .unwrap(),
        "--threads must be in 1..=",
    );
    fails_with(
        &run(&["eval-rl", "--weights", s(&agent()), "--episodes", "1", "--threads", "0"]),
        "--threads",
    );
    fails_with(
        &run(&["train-rl", "--steps", "0", "--out", s(&dir.path().join("rl"))]),
        "--steps must be >= 1",
    );
    // replay --check of a run with no decision to re-check (a dataset, not a run)
    let data = dir.path().join("data.mcap");
    ok(&simulate(&data, 2, 1));
    let o = run(&["replay", s(&data), "--check"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
}

/// Class 9: a write failure (here the file-size limit, as a full disk would) is reported with
/// its cause, the unfinished MCAP is named, and no temporary file of an atomic write is left.
#[test]
fn write_failures_are_reported_with_their_cause() {
    use std::os::unix::process::CommandExt;
    let dir = tempfile::tempdir().unwrap();
    let limited = |args: Vec<String>| {
        let mut c = usview();
        c.args(args);
        // SAFETY: only async-signal-safe calls between fork and exec
        unsafe {
            c.pre_exec(|| {
                libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
                let lim = libc::rlimit {
                    rlim_cur: 300_000,
                    rlim_max: 300_000,
                };
                libc::setrlimit(libc::RLIMIT_FSIZE, &lim);
                Ok(())
            });
        }
        c.output().unwrap()
    };
    let out = dir.path().join("run.mcap");
    let o = limited(acquire(&[
        "--perception",
        "labels",
        "--episodes",
        "20",
        "--image-size",
        "96",
        "--out",
        s(&out),
    ]));
    fails_with(&o, "too large");
    assert!(
        stderr(&o).contains(".partial-"),
        "the unfinished file is named: {}",
        stderr(&o)
    );
    // simulate: the same, with the cause in the message
    let o = limited(
        [
            "simulate",
            "--phantom-seeds",
            "1",
            "--views",
            "near-a4c",
            "--count",
            "200",
            "--size",
            "96",
            "--spacing-mm",
            "2",
        ]
        .iter()
        .map(|a| a.to_string())
        .chain(["--out".to_string(), s(&dir.path().join("sim.mcap")).to_string()])
        .collect(),
    );
    fails_with(&o, "too large");
    let tmp: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp"))
        .collect();
    assert!(tmp.is_empty(), "atomic writes left {tmp:?}");
}

/// Patch bytes of a copy of a NIfTI fixture.
fn patched_nifti(dir: &Path, name: &str, patch: &[(usize, &[u8])]) -> PathBuf {
    let mut b = std::fs::read(root().join("tests/data/nifti/int16_pixdim.nii")).unwrap();
    for (at, bytes) in patch {
        b[*at..*at + bytes.len()].copy_from_slice(bytes);
    }
    let p = dir.join(name);
    std::fs::write(&p, b).unwrap();
    p
}

/// Class 10: lenient inputs are read as nibabel reads them or refused with the field named.
#[test]
fn lenient_inputs_are_refused_or_read_as_nibabel_does() {
    let dir = tempfile::tempdir().unwrap();
    let reference = usview::volume::load_label_nifti(&root().join("tests/data/nifti/int16_pixdim.nii")).unwrap();
    // negative pixdim without qform/sform: magnitudes (no mirror), on any axis
    for (axis, at) in [(1, 80usize), (3, 88)] {
        let v = -(f32::from_le_bytes(
            std::fs::read(root().join("tests/data/nifti/int16_pixdim.nii")).unwrap()[at..at + 4]
                .try_into()
                .unwrap(),
        ));
        let p = patched_nifti(dir.path(), &format!("neg{axis}.nii"), &[(at, &v.to_le_bytes())]);
        let vol = usview::volume::load_label_nifti(&p).unwrap();
        assert_eq!(
            vol.world_from_voxel, reference.world_from_voxel,
            "pixdim[{axis}] < 0 must not mirror"
        );
    }
    // scl_inter = +-inf with a slope that applies
    for inter in [f32::INFINITY, f32::NEG_INFINITY] {
        let p = patched_nifti(
            dir.path(),
            "inf.nii",
            &[(112, &2f32.to_le_bytes()), (116, &inter.to_le_bytes())],
        );
        let e = usview::volume::load_label_nifti(&p).unwrap_err().to_string();
        assert!(e.contains("scl_inter") && e.contains(p.to_str().unwrap()), "{e}");
    }
    // a bitpix that does not match the datatype: named, not "truncated"
    for bitpix in [8i16, 32] {
        let p = patched_nifti(dir.path(), "bitpix.nii", &[(72, &bitpix.to_le_bytes())]);
        let e = usview::volume::load_label_nifti(&p).unwrap_err().to_string();
        assert!(e.contains("bitpix") && !e.contains("truncated"), "{e}");
        assert_eq!(e.matches(p.to_str().unwrap()).count(), 1, "the path once: {e}");
    }
    // train-seg: class names and num_classes disagree
    let data = dir.path().join("seg.mcap");
    ok(&simulate(&data, 2, 1));
    let cfg = dir.path().join("bad.toml");
    std::fs::write(
        &cfg,
        "[model]\nscale = \"n\"\nnum_classes = 3\nimgsz = 64\n[data]\nclass_names = [\"RV\", \"LV\", \"RA\", \"LA\", \"MV\", \"TV\", \"AO\"]\n",
    )
    .unwrap();
    fails_with(
        &run(&[
            "train-seg",
            "--config",
            s(&cfg),
            "--data",
            s(&data),
            "--out",
            s(&dir.path().join("r")),
        ]),
        "num_classes",
    );
    // a YOLO folder whose nc differs from its names, or with coordinates above 1
    let yolo = dir.path().join("yolo");
    ok(&run(&["export-yolo", "--data", s(&data), "--out", s(&yolo)]));
    let yaml = yolo.join("data.yaml");
    let text = std::fs::read_to_string(&yaml).unwrap();
    assert!(text.contains("nc: 7"), "{text}");
    std::fs::write(&yaml, text.replace("nc: 7", "nc: 3")).unwrap();
    fails_with(
        &run(&["fit-priors", "--yolo", s(&yaml), "--out", s(&dir.path().join("p.toml"))]),
        "nc is 3",
    );
    std::fs::write(&yaml, &text).unwrap();
    let label = std::fs::read_dir(yolo.join("labels/train"))
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .find(|p| std::fs::metadata(p).unwrap().len() > 0)
        .unwrap();
    std::fs::write(&label, "1 0.1 0.1 1.7 0.1 0.5 0.9\n").unwrap();
    let o = run(&[
        "train-seg",
        "--data",
        s(&yaml),
        "--out",
        s(&dir.path().join("r2")),
        "--epochs",
        "1",
    ]);
    fails_with(&o, "outside [0, 1]");
}
