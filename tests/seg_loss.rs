//! The YOLO11-seg loss: golden comparison of the task-aligned assigner and of the four loss
//! components with a PyTorch reimplementation of Ultralytics 8.3.0's maths
//! (`tests/data/make_seg_loss_golden.py`, relative error < 1e-5), and a tiny model whose loss
//! falls over a few dozen optimiser steps.
//!
//! Regenerate the fixtures: `. scripts/env.sh && $USVIEW_PYTHON tests/data/make_seg_loss_golden.py`.

use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};
use usview::seg::{
    overlap_label_map, GtInstance, SegLoss, SegLossConfig, SegModelConfig, SegOutput, SegTargets, TaskAlignedAssigner,
    YoloSeg, STRIDES,
};

mod common;
use common::{assert_close, TOL};

fn npy(name: &str) -> Tensor {
    common::npy("seg_loss", name)
}

#[test]
fn assigner_matches_reference() {
    let out = TaskAlignedAssigner::default().assign(
        &npy("assign_pd_scores"),
        &npy("assign_pd_bboxes"),
        &npy("assign_anc_points"),
        &npy("assign_gt_labels"),
        &npy("assign_gt_bboxes"),
        &npy("assign_mask_gt"),
    );
    let fg_want = npy("assign_fg_mask").gt(0.5);
    assert!(out.fg_mask.equal(&fg_want), "foreground masks differ");
    assert!(
        fg_want.sum(Kind::Int64).int64_value(&[]) > 20,
        "the fixture has foreground"
    );
    assert_close("target_scores", &out.target_scores, &npy("assign_target_scores"));
    let idx_got = out.target_gt_idx.masked_select(&fg_want);
    let idx_want = npy("assign_target_gt_idx").masked_select(&fg_want);
    assert!(idx_got.equal(&idx_want), "assigned GT indices differ");
    let fg4 = fg_want.unsqueeze(-1);
    assert_close(
        "target_bboxes (fg)",
        &out.target_bboxes.masked_select(&fg4),
        &npy("assign_target_bboxes").masked_select(&fg4),
    );
}

/// The fixture's GT rows `[valid, class, x1, y1, x2, y2]` as targets.
fn fixture_targets() -> SegTargets {
    let gt = npy("gt");
    let (b, m, _) = gt.size3().unwrap();
    let rows: Vec<f32> = gt.view([-1]).try_into().unwrap();
    let instances = (0..b as usize)
        .map(|i| {
            (0..m as usize)
                .map(|k| &rows[(i * m as usize + k) * 6..][..6])
                .filter(|r| r[0] > 0.5)
                .map(|r| GtInstance {
                    class_id: r[1] as usize,
                    box_xyxy_px: [r[2], r[3], r[4], r[5]],
                })
                .collect()
        })
        .collect();
    SegTargets {
        instances,
        overlap_masks: npy("overlap"),
    }
}

#[test]
fn loss_components_match_reference() {
    let box_dist = npy("box_dist").set_requires_grad(true);
    let out = SegOutput {
        box_dist: box_dist.shallow_clone(),
        cls_logits: npy("cls_logits"),
        mask_coeffs: npy("mask_coeffs"),
        proto: npy("proto"),
        feature_sizes: [(12, 16), (6, 8), (3, 4)],
        strides: STRIDES,
    };
    let parts = SegLoss::new(&SegLossConfig::default())
        .loss(&out, &fixture_targets())
        .expect("valid targets");
    let want: Vec<f32> = npy("loss_items").try_into().unwrap();
    let got = parts.components();
    for (name, (g, w)) in ["box", "seg", "cls", "dfl"].iter().zip(got.iter().zip(&want)) {
        let err = (g - *w as f64).abs() / (*w as f64).abs();
        eprintln!("{name}: ours {g:.7} reference {w:.7} relative error {err:.2e}");
        assert!(err < TOL, "{name}: {g} vs {w}");
    }
    assert_close("total", &parts.total.view([1]), &npy("loss_total"));
    parts.total.backward();
    let grad = box_dist.grad();
    assert!(
        grad.defined() && grad.abs().sum(Kind::Float).double_value(&[]) > 0.0,
        "the box loss has a gradient"
    );
}

/// A synthetic 64x64 image: a bright rectangle (class 0) and a dimmer ellipse (class 1) on a
/// dark background. Returns the image `(3, 64, 64)`, the instances, and their masks at 16x16.
fn synthetic_image(shift: i64) -> (Tensor, Vec<GtInstance>, Tensor) {
    let size = 64i64;
    let mut img = vec![0.1f32; (size * size) as usize];
    let mut masks = vec![0u8; 2 * 16 * 16];
    let rect = [6 + shift, 8, 30 + shift, 28]; // x1, y1, x2, y2 in pixels
    let (ecx, ecy, erx, ery) = (44.0 - shift as f32, 42.0, 14.0, 10.0);
    for y in 0..size {
        for x in 0..size {
            let (fx, fy) = (x as f32 + 0.5, y as f32 + 0.5);
            let in_rect = x >= rect[0] && x < rect[2] && y >= rect[1] && y < rect[3];
            let in_ell = ((fx - ecx) / erx).powi(2) + ((fy - ecy) / ery).powi(2) <= 1.0;
            if in_rect {
                img[(y * size + x) as usize] = 0.9;
            } else if in_ell {
                img[(y * size + x) as usize] = 0.5;
            }
        }
    }
    for my in 0..16i64 {
        for mx in 0..16i64 {
            let (fx, fy) = (mx as f32 * 4.0 + 2.0, my as f32 * 4.0 + 2.0);
            let in_rect = fx >= rect[0] as f32 && fx < rect[2] as f32 && fy >= rect[1] as f32 && fy < rect[3] as f32;
            let in_ell = ((fx - ecx) / erx).powi(2) + ((fy - ecy) / ery).powi(2) <= 1.0;
            masks[(my * 16 + mx) as usize] = u8::from(in_rect);
            masks[(256 + my * 16 + mx) as usize] = u8::from(in_ell);
        }
    }
    let instances = vec![
        GtInstance {
            class_id: 0,
            box_xyxy_px: [rect[0] as f32, rect[1] as f32, rect[2] as f32, rect[3] as f32],
        },
        GtInstance {
            class_id: 1,
            box_xyxy_px: [ecx - erx, ecy - ery, ecx + erx, ecy + ery],
        },
    ];
    let img = Tensor::from_slice(&img).view([1, size, size]).repeat([3, 1, 1]);
    (img, instances, Tensor::from_slice(&masks).view([2, 16, 16]))
}

#[test]
fn loss_decreases_on_a_tiny_model() {
    tch::manual_seed(0);
    // One intra-op thread: on a small shared CPU, two libtorch threads competing with other
    // processes make this loop ~50x slower (measured: 107 s vs 2.2 s for 24 steps).
    tch::set_num_threads(1);
    let vs = nn::VarStore::new(Device::Cpu);
    let model = YoloSeg::new(&vs.root(), &SegModelConfig::n(2).with_imgsz(64));
    let mut images = Vec::new();
    let mut instances = Vec::new();
    let mut maps = Vec::new();
    for shift in [0, 6] {
        let (img, inst, masks) = synthetic_image(shift);
        let (map, order) = overlap_label_map(&masks);
        images.push(img);
        instances.push(order.iter().map(|&i| inst[i]).collect::<Vec<_>>());
        maps.push(map);
    }
    let x = Tensor::stack(&images, 0);
    let targets = SegTargets {
        instances,
        overlap_masks: Tensor::stack(&maps, 0),
    };
    let loss_fn = SegLoss::new(&SegLossConfig::default());
    let mut opt = nn::AdamW::default().build(&vs, 2e-3).unwrap();
    let steps = 40;
    let mut history = Vec::with_capacity(steps);
    let start = std::time::Instant::now();
    for _ in 0..steps {
        let out = model.forward_t(&x, true);
        let parts = loss_fn.loss(&out, &targets).expect("valid targets");
        opt.backward_step(&parts.total);
        history.push(parts.total.double_value(&[]));
    }
    eprintln!(
        "{steps} steps in {:.1} s, losses {history:.1?}",
        start.elapsed().as_secs_f64()
    );
    let first = history[..5].iter().sum::<f64>() / 5.0;
    let last = history[steps - 5..].iter().sum::<f64>() / 5.0;
    assert!(history.iter().all(|l| l.is_finite()));
    assert!(
        last < 0.4 * first,
        "mean loss of the last 5 steps {last:.2} is not below 0.4 x the first 5 {first:.2}"
    );
}
