//! Golden tests of the YOLO11-seg blocks and graph against an independent PyTorch build
//! (`tests/data/make_seg_golden.py`): same weights, same inputs, outputs within 1e-5 relative
//! error (max |ours - ref| / max |ref|).
//!
//! Regenerate the fixtures: `. scripts/env.sh && $USVIEW_PYTHON tests/data/make_seg_golden.py`.

use std::path::{Path, PathBuf};
use tch::nn::{self, ModuleT};
use tch::{Device, Kind, Tensor};
use usview::seg::{
    count_parameters, decode_predictions, Attention, C2Psa, C3k2, SegModelConfig, Segment, YoloSeg, NUM_MASKS,
};

mod common;
use common::assert_close;

fn npy(name: &str) -> Tensor {
    common::npy("seg", name)
}

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/seg").join(name)
}

/// A fresh store holding one block under `prefix`, its weights loaded from the fixture file;
/// the block's variables and the file's `prefix.*` tensors must be the same set of names.
fn load_block<B>(prefix: &str, build: impl FnOnce(&nn::Path) -> B) -> (nn::VarStore, B) {
    let mut vs = nn::VarStore::new(Device::Cpu);
    let block = build(&(vs.root() / prefix));
    let path = data("weights.safetensors");
    vs.load(&path).expect("loading golden weights");
    let mut in_file: Vec<String> = Tensor::read_safetensors(&path)
        .expect("reading golden weights")
        .into_iter()
        .map(|(name, _)| name)
        .filter(|name| name.starts_with(&format!("{prefix}.")))
        .collect();
    let mut ours: Vec<String> = vs.variables().into_keys().collect();
    in_file.sort();
    ours.sort();
    assert_eq!(
        ours, in_file,
        "{prefix}: variable names differ from the PyTorch state dict"
    );
    (vs, block)
}

fn eval_block(prefix: &str, block: &impl ModuleT) {
    let y = tch::no_grad(|| block.forward_t(&npy(&format!("{prefix}_x")), false));
    assert_close(prefix, &y, &npy(&format!("{prefix}_y")));
}

#[test]
fn c3k2_with_bottlenecks_matches_pytorch() {
    let (_vs, block) = load_block("c3k2_f", |p| C3k2::new(p, 32, 64, 2, false, 0.25, true));
    eval_block("c3k2_f", &block);
}

#[test]
fn c3k2_train_mode_uses_batch_stats_and_momentum_003() {
    let (vs, block) = load_block("c3k2_f", |p| C3k2::new(p, 32, 64, 2, false, 0.25, true));
    let y = tch::no_grad(|| block.forward_t(&npy("c3k2_f_x"), true));
    assert_close("c3k2_f train output", &y, &npy("c3k2_f_train_y"));
    let vars = vs.variables();
    assert_close(
        "cv1.bn.running_mean after one step",
        &vars["c3k2_f.cv1.bn.running_mean"],
        &npy("c3k2_f_train_cv1_bn_running_mean"),
    );
    assert_close(
        "m.1.cv2.bn.running_var after one step",
        &vars["c3k2_f.m.1.cv2.bn.running_var"],
        &npy("c3k2_f_train_m_1_cv2_bn_running_var"),
    );
}

#[test]
fn c3k2_with_c3k_matches_pytorch() {
    let (_vs, block) = load_block("c3k2_t", |p| C3k2::new(p, 48, 48, 2, true, 0.5, true));
    eval_block("c3k2_t", &block);
}

#[test]
fn c2psa_matches_pytorch() {
    let (_vs, block) = load_block("c2psa", |p| C2Psa::new(p, 128, 128, 1, 0.5));
    eval_block("c2psa", &block);
}

#[test]
fn two_head_attention_matches_pytorch() {
    let (_vs, block) = load_block("attn", |p| Attention::new(p, 64, 2, 0.5));
    eval_block("attn", &block);
}

#[test]
fn segment_head_matches_pytorch() {
    let (_vs, head) = load_block("segment", |p| Segment::new(p, 3, NUM_MASKS, 16, [16, 16, 24]));
    let feats = [npy("segment_p3"), npy("segment_p4"), npy("segment_p5")];
    let out = tch::no_grad(|| head.forward_t(&feats, false));
    assert_close("box_dist", &out.box_dist, &npy("segment_box_dist"));
    assert_close("cls_logits", &out.cls_logits, &npy("segment_cls"));
    assert_close("mask_coeffs", &out.mask_coeffs, &npy("segment_mc"));
    assert_close("proto", &out.proto, &npy("segment_proto"));
    assert_close("decoded", &decode_predictions(&out), &npy("segment_pred"));
    // The frozen DFL conv and the pure expectation agree.
    let via_module = head.detect().dfl().forward_t(&out.box_dist, false);
    assert_close("dfl", &usview::seg::dfl_expectation(&out.box_dist), &via_module);
}

// ------------------------------------------------------------- full graph, pattern weights

/// SplitMix64 finaliser, as `splitmix64` in make_seg_golden.py.
fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// `pattern_fill` of make_seg_golden.py: the k-th variable by sorted name gets deterministic
/// values by role (BN statistics, BN affine, biases, conv weights ~ U(±sqrt(6/fan_in))).
fn pattern_fill(vs: &nn::VarStore) {
    let vars = vs.variables();
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    for (k, name) in names.into_iter().enumerate() {
        if name.ends_with("dfl.conv.weight") {
            continue;
        }
        let t = &vars[name];
        let shape = t.size();
        let fan_in = if shape.len() >= 2 {
            shape[1] * shape[2..].iter().product::<i64>()
        } else {
            1
        };
        let vals: Vec<f32> = (0..t.numel() as u64)
            .map(|j| {
                let bits = splitmix64(((k as u64) << 32) | j) >> 11;
                let u = bits as f64 / (1u64 << 53) as f64 * 2.0 - 1.0;
                let v = if name.ends_with("running_var") {
                    1.0 + 0.5 * u
                } else if name.ends_with("running_mean") || name.ends_with("bias") {
                    0.1 * u
                } else if name.ends_with("bn.weight") {
                    1.0 + 0.25 * u
                } else {
                    u * (6.0 / fan_in as f64).sqrt()
                };
                v as f32
            })
            .collect();
        tch::no_grad(|| {
            let mut t = t.shallow_clone();
            t.copy_(&Tensor::from_slice(&vals).view(shape.as_slice()));
        });
    }
}

#[test]
fn full_yolo11n_seg_graph_matches_pytorch() {
    let vs = nn::VarStore::new(Device::Cpu);
    let model = YoloSeg::new(&vs.root(), &SegModelConfig::n(7).with_imgsz(96));
    assert_eq!(
        count_parameters(&vs),
        2_843_973,
        "the PyTorch reference's count at nc = 7"
    );
    pattern_fill(&vs);
    let x = npy("yolo_n_x");
    assert_eq!(x.size(), vec![1, 3, 64, 96]);
    let out = tch::no_grad(|| model.forward_t(&x, false));
    assert_close("box_dist", &out.box_dist, &npy("yolo_n_box_dist"));
    assert_close("cls_logits", &out.cls_logits, &npy("yolo_n_cls"));
    assert_close("proto", &out.proto, &npy("yolo_n_proto"));
    let pred = decode_predictions(&out);
    assert_eq!(pred.kind(), Kind::Float);
    assert_close("decoded", &pred, &npy("yolo_n_pred"));
}
