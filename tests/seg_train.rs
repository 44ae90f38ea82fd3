//! Segmentation training, checkpoints, weights checks and evaluation, by behaviour: a tiny run on
//! synthetic 64x64 images whose loss falls, a checkpoint that resumes to the same state as an
//! uninterrupted run, a weights file whose tensor shapes do not fit its config (the error names
//! the tensor), and `train-seg` / `eval-seg` at the process boundary on a tiny YOLO folder.
use std::path::Path;
use std::process::Command;
use std::sync::Mutex;
use tch::nn::VarStore;
use tch::{Device, Tensor};
use usview::seg::{
    save_atomic, train, LoadedModel, SegModelConfig, TrainOptions, TrainPrecision, WeightsError, YoloSeg,
};

mod common;
use common::{synthetic, tiny_config, tiny_dataset as dataset};

/// `tch::manual_seed` is process-global: runs that must be reproducible do not overlap.
static SERIAL: Mutex<()> = Mutex::new(());

fn opts(out: &Path, resume: bool, stop_after_epochs: Option<usize>) -> TrainOptions {
    TrainOptions {
        out: out.to_path_buf(),
        resume,
        device: Device::Cpu,
        progress: false,
        stop_after_epochs,
    }
}

#[test]
fn tiny_training_loss_decreases() {
    tiny_training_loss_decreases_in(TrainPrecision::Fp32);
}

#[test]
fn tiny_training_loss_decreases_in_bf16() {
    tiny_training_loss_decreases_in(TrainPrecision::Bf16);
}

fn tiny_training_loss_decreases_in(precision: TrainPrecision) {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let train_ds = dataset(8, 1);
    let val_ds = dataset(4, 2);
    let mut cfg = tiny_config(6);
    cfg.train.precision = precision;
    let s = train(&cfg, &train_ds, Some(&val_ds), &opts(dir.path(), false, None)).unwrap();
    assert_eq!(s.epochs_done, 6);
    let text = std::fs::read_to_string(dir.path().join("metrics.json")).unwrap();
    let hist: Vec<serde_json::Value> = serde_json::from_str(&text).unwrap();
    // [box, seg, cls, dfl]: the box, class and DFL terms are weighted by the assigner's alignment,
    // which starts near zero and grows as boxes improve, so their sum is not monotone early on; the
    // mask term is a mean over the assigned anchors and must fall.
    let part = |r: &serde_json::Value, k: usize| r["loss"][k].as_f64().unwrap();
    let seg: Vec<f64> = hist.iter().map(|r| part(r, 1)).collect();
    eprintln!("{precision:?}: mask loss per epoch: {seg:?}");
    let last = (seg[4] + seg[5]) / 2.0;
    assert!(
        last < 0.75 * seg[0],
        "{precision:?}: mask loss did not fall: first epoch {:.3}, last two {last:.3}",
        seg[0]
    );
    assert!(
        part(&hist[5], 0) > 0.0 && part(&hist[5], 3) > 0.0,
        "anchors were assigned"
    );
    for f in [
        "config.toml",
        "best.safetensors",
        "best.toml",
        "last.safetensors",
        "metrics.csv",
        "curves.png",
    ] {
        assert!(dir.path().join(f).is_file(), "{f} missing");
    }
    assert!(hist[5]["val"]["fitness"].as_f64().is_some());
}

#[test]
fn checkpoint_resumes_to_the_same_state() {
    // bf16: the working copy is rebuilt from the master on resume, so it must match too
    for precision in [TrainPrecision::Fp32, TrainPrecision::Bf16] {
        checkpoint_resumes_to_the_same_state_in(precision);
    }
}

fn checkpoint_resumes_to_the_same_state_in(precision: TrainPrecision) {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    let train_ds = dataset(8, 5);
    let mut cfg = tiny_config(2);
    cfg.train.precision = precision;
    let straight = tempfile::tempdir().unwrap();
    train(&cfg, &train_ds, None, &opts(straight.path(), false, None)).unwrap();
    let split = tempfile::tempdir().unwrap();
    let s1 = train(&cfg, &train_ds, None, &opts(split.path(), false, Some(1))).unwrap();
    assert!(s1.interrupted && s1.epochs_done == 1);
    assert!(
        train(&cfg, &train_ds, None, &opts(split.path(), false, None)).is_err(),
        "a second run needs --resume"
    );
    let s2 = train(&cfg, &train_ds, None, &opts(split.path(), true, None)).unwrap();
    assert_eq!(s2.epochs_done, 2);
    for f in [
        "last.safetensors",
        "checkpoint/model.safetensors",
        "checkpoint/optim.safetensors",
    ] {
        let a = Tensor::read_safetensors(straight.path().join(f)).unwrap();
        let b: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(split.path().join(f))
            .unwrap()
            .into_iter()
            .collect();
        assert_eq!(a.len(), b.len(), "{f}");
        for (name, t) in a {
            assert!(t.equal(&b[&name]), "{precision:?} {f}: {name} differs after resume");
        }
    }
}

#[test]
fn weights_shape_mismatch_names_the_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let vs = VarStore::new(Device::Cpu);
    let _m = YoloSeg::new(&vs.root(), &SegModelConfig::n(3).with_imgsz(64));
    let w = dir.path().join("model.safetensors");
    save_atomic(&vs, &w).unwrap();
    std::fs::write(
        dir.path().join("model.toml"),
        "[model]\nscale = \"n\"\nnum_classes = 4\nimgsz = 64\n",
    )
    .unwrap();
    let err = LoadedModel::load(&w, Device::Cpu).unwrap_err();
    assert!(matches!(err, WeightsError::Shape { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("tensor model.23.cv3.0.2.bias") && msg.contains("[3]") && msg.contains("[4]"),
        "{msg}"
    );
    assert_eq!(msg.lines().count(), 1);
    std::fs::write(
        dir.path().join("model.toml"),
        "[model]\nscale = \"n\"\nnum_classes = 3\nimgsz = 64\n",
    )
    .unwrap();
    LoadedModel::load(&w, Device::Cpu).unwrap();
}

#[test]
fn train_and_eval_commands_on_a_tiny_yolo_folder() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("yolo");
    let mut wr = usview::logs::yolo::YoloWriter::new(&root, Default::default()).unwrap();
    for (split, seed, n) in [("train", 11, 6), ("val", 12, 3), ("test", 13, 3)] {
        for (i, (img, map)) in synthetic(n, seed).iter().enumerate() {
            wr.add(split, &format!("f{i}"), 64, 64, img, map).unwrap();
        }
    }
    let yaml = wr.finish().unwrap();
    let cfg_path = dir.path().join("tiny.toml");
    let mut cfg = tiny_config(1);
    cfg.train.batch = 3;
    std::fs::write(&cfg_path, cfg.to_toml()).unwrap();
    let run = dir.path().join("run");
    let bin = env!("CARGO_BIN_EXE_usview");
    let out = Command::new(bin)
        .args(["train-seg", "--config"])
        .arg(&cfg_path)
        .arg("--data")
        .arg(&yaml)
        .arg("--out")
        .arg(&run)
        .args(["--threads", "1"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "train-seg failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json = dir.path().join("m.json");
    let out = Command::new(bin)
        .args(["eval-seg", "--weights"])
        .arg(&run)
        .arg("--data")
        .arg(&yaml)
        .arg("--json")
        .arg(&json)
        .args(["--threads", "1"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "eval-seg failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for key in [
        "mask.mAP50",
        "mask.mAP50_95",
        "box.mAP50",
        "box.mAP50_95",
        "precision",
        "recall",
    ] {
        let v = m[key].as_f64().unwrap_or_else(|| panic!("{key} missing: {m}"));
        assert!((0.0..=1.0).contains(&v), "{key} = {v}");
    }
    assert!(m.get("mIoU").is_some() && m.get("mDice").is_some());
    assert_eq!(m["images"].as_u64(), Some(3), "the test split");
    assert_eq!(m["per_class"].as_array().map(Vec::len), Some(7));
    // a bad weights path is a one-line error
    let out = Command::new(bin)
        .args(["eval-seg", "--weights", "/nonexistent", "--data"])
        .arg(&yaml)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no such weights file") && err.trim().lines().count() == 1,
        "{err}"
    );
}

#[test]
fn fine_tuning_starts_from_the_given_weights() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    let train_ds = dataset(8, 7);
    let first = tempfile::tempdir().unwrap();
    train(&tiny_config(3), &train_ds, None, &opts(first.path(), false, None)).unwrap();
    let mask_loss = |dir: &Path, epoch: usize| {
        let text = std::fs::read_to_string(dir.join("metrics.json")).unwrap();
        let hist: Vec<serde_json::Value> = serde_json::from_str(&text).unwrap();
        hist[epoch]["loss"][1].as_f64().unwrap()
    };
    let mut cfg = tiny_config(1);
    cfg.train.init_weights = Some(first.path().join("last.safetensors"));
    let tuned = tempfile::tempdir().unwrap();
    train(&cfg, &train_ds, None, &opts(tuned.path(), false, None)).unwrap();
    let (scratch, tuned_loss) = (mask_loss(first.path(), 0), mask_loss(tuned.path(), 0));
    assert!(
        tuned_loss < 0.9 * scratch,
        "a fine-tune's first epoch (mask loss {tuned_loss:.3}) should start where the given weights left off, not from scratch ({scratch:.3})"
    );
    let saved = std::fs::read_to_string(tuned.path().join("config.toml")).unwrap();
    assert!(saved.contains("init_weights"), "the run records what it started from");
    // weights of another model are refused with the tensor named
    let mut other = tiny_config(1);
    other.model = SegModelConfig::n(3).with_imgsz(64);
    other.data.class_names.truncate(3);
    other.train.init_weights = cfg.train.init_weights.clone();
    let dir = tempfile::tempdir().unwrap();
    let err = train(&other, &train_ds, None, &opts(dir.path(), false, None)).unwrap_err();
    let msg = format!("{err:#}");
    assert!(msg.contains("train.init_weights") && msg.contains("tensor"), "{msg}");
}
