#!/usr/bin/env python3
"""Reference for tests/seg_metrics.rs: a small NumPy reimplementation (no ultralytics import) of
Ultralytics 8.3.0's `ap_per_class` / `compute_ap` / `smooth` and of the validator's greedy
`match_predictions`.

  ap_reference.py CASES.json      reads [{"tp", "conf", "pred_cls", "target_cls"} | {"iou", "pred_cls",
                                  "gt_cls"}, ...] and prints the results as JSON on stdout
  ap_reference.py --fixture       writes tests/data/seg_loss/ap_cases.json: seeded random cases and
                                  their results, read by the test without Python

Run: . scripts/env.sh && $USVIEW_PYTHON tests/data/ap_reference.py --fixture
"""
import json
import sys
from pathlib import Path

import numpy as np
import torch

IOUV = torch.linspace(0.5, 0.95, 10)  # fp32, as the validator holds them
trapezoid = getattr(np, "trapezoid", None) or np.trapz


def smooth(y, f=0.05):
    nf = round(len(y) * f * 2) // 2 + 1
    pad = np.ones(nf // 2)
    yp = np.concatenate((pad * y[0], y, pad * y[-1]), 0)
    return np.convolve(yp, np.ones(nf) / nf, mode="valid")


def compute_ap(recall, precision):
    mrec = np.concatenate(([0.0], recall, [1.0]))
    mpre = np.concatenate(([1.0], precision, [0.0]))
    mpre = np.flip(np.maximum.accumulate(np.flip(mpre)))
    x = np.linspace(0, 1, 101)
    return trapezoid(np.interp(x, mrec, mpre), x)


def ap_per_class(tp, conf, pred_cls, target_cls, eps=1e-16):
    order = np.argsort(-conf, kind="stable")
    tp, conf, pred_cls = tp[order], conf[order], pred_cls[order]
    classes, nt = np.unique(target_cls, return_counts=True)
    x = np.linspace(0, 1, 1000)
    ap = np.zeros((len(classes), tp.shape[1]))
    p_curve = np.zeros((len(classes), 1000))
    r_curve = np.zeros((len(classes), 1000))
    for ci, c in enumerate(classes):
        sel = pred_cls == c
        n_l, n_p = nt[ci], sel.sum()
        if n_p == 0 or n_l == 0:
            continue
        fpc = (1 - tp[sel]).cumsum(0)
        tpc = tp[sel].cumsum(0)
        recall = tpc / (n_l + eps)
        precision = tpc / (tpc + fpc)
        r_curve[ci] = np.interp(-x, -conf[sel], recall[:, 0], left=0)
        p_curve[ci] = np.interp(-x, -conf[sel], precision[:, 0], left=1)
        for j in range(tp.shape[1]):
            ap[ci, j] = compute_ap(recall[:, j], precision[:, j])
    f1 = 2 * p_curve * r_curve / (p_curve + r_curve + eps)
    i = smooth(f1.mean(0), 0.1).argmax()
    return dict(classes=classes.astype(int).tolist(), ap=ap.tolist(), p=p_curve[:, i].tolist(),
                r=r_curve[:, i].tolist(), f1=f1[:, i].tolist())


def match_predictions(pred_classes, true_classes, iou):
    correct = np.zeros((len(pred_classes), len(IOUV)), dtype=bool)
    iou = iou * (true_classes[:, None] == pred_classes)
    for t, thr in enumerate(IOUV.tolist()):
        matches = np.array(np.nonzero(iou >= thr)).T
        if matches.shape[0]:
            if matches.shape[0] > 1:
                matches = matches[iou[matches[:, 0], matches[:, 1]].argsort(kind="stable")[::-1]]
                matches = matches[np.unique(matches[:, 1], return_index=True)[1]]
                matches = matches[np.unique(matches[:, 0], return_index=True)[1]]
            correct[matches[:, 1].astype(int), t] = True
    return correct.tolist()


def run(case):
    if "iou" in case:
        m, n = len(case["gt_cls"]), len(case["pred_cls"])
        iou = np.asarray(case["iou"], dtype=np.float32).reshape(m, n)
        return dict(correct=match_predictions(np.asarray(case["pred_cls"]), np.asarray(case["gt_cls"]), iou))
    return ap_per_class(np.asarray(case["tp"], dtype=bool).reshape(-1, 10), np.asarray(case["conf"], dtype=np.float64),
                        np.asarray(case["pred_cls"]), np.asarray(case["target_cls"]))


def random_cases(seed=7):
    rng = np.random.default_rng(seed)
    cases = []
    for k in range(12):
        n, nc = int(rng.integers(1, 400)), int(rng.integers(1, 6))
        quality = rng.uniform(0.1, 0.9)
        tp = rng.random((n, 1)) < quality * np.linspace(1.0, 0.4, 10)[None]  # stricter thresholds: fewer TP
        tp = np.cumprod(tp, axis=1).astype(bool)  # a TP at a strict threshold is one at looser ones
        conf = rng.random(n) * (0.5 + 0.5 * tp[:, 0])  # TPs tend to be more confident
        pred_cls = rng.integers(0, nc + (k % 3 == 0), n)  # sometimes a class with no GT
        target_cls = rng.integers(0, nc, int(rng.integers(1, 300)))
        cases.append(dict(tp=tp.astype(int).tolist(), conf=conf.tolist(), pred_cls=pred_cls.tolist(),
                          target_cls=target_cls.tolist()))
    for _ in range(8):
        m, n, nc = int(rng.integers(1, 12)), int(rng.integers(1, 30)), int(rng.integers(1, 4))
        iou = np.where(rng.random((m, n)) < 0.4, rng.uniform(0.3, 1.0, (m, n)), 0.0).astype(np.float32)
        cases.append(dict(iou=iou.reshape(-1).tolist(), pred_cls=rng.integers(0, nc, n).tolist(),
                          gt_cls=rng.integers(0, nc, m).tolist()))
    return cases


def main():
    if sys.argv[1:] == ["--fixture"]:
        cases = random_cases()
        out = Path(__file__).resolve().parent / "seg_loss" / "ap_cases.json"
        out.write_text(json.dumps([dict(input=c, output=run(c)) for c in cases]))
        print(f"wrote {len(cases)} cases to {out}")
        return
    cases = json.loads(Path(sys.argv[1]).read_text())
    print(json.dumps([run(c) for c in cases]))


if __name__ == "__main__":
    main()
