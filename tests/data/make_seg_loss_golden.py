#!/usr/bin/env python3
"""Golden fixtures for tests/seg_loss.rs: the YOLO11-seg loss and its task-aligned assigner.

A plain-PyTorch reimplementation (no ultralytics import) of the maths of Ultralytics 8.3.0
`v8SegmentationLoss` + `TaskAlignedAssigner` (topk 10, alpha 0.5, beta 6, eps 1e-9), run on fixed
random head outputs and hand-placed ground truth:

  batch of 3 images at 96 x 128 (P3 12x16, P4 6x8, P5 3x4: A = 252 anchors; prototypes 24 x 32),
  nc = 3; image 0: three overlapping instances, image 1: one instance + one box too small to
  contain an anchor centre, image 2: no instance.  Masks are ellipses inscribed in the boxes,
  rasterised at prototype resolution and painted as an overlap label map (largest first, k + 1).

Writes tests/data/seg_loss/:
  box_dist.npy (B,64,A)  cls_logits.npy (B,nc,A)  mask_coeffs.npy (B,32,A)  proto.npy (B,32,24,32)
  gt.npy (B, M, 6) rows [valid, class, x1, y1, x2, y2] (pixels, overlap-map order)
  overlap.npy (B, 24, 32) int64
  loss_items.npy (4,) [box, seg, cls, dfl] after gains;  loss_total.npy (1,)
  assign_*.npy    the assigner's inputs (pd_scores, pd_bboxes, anc_points, gt_labels, gt_bboxes,
                  mask_gt) and outputs (target_scores, fg_mask as float, target_gt_idx, target_bboxes)

Run: . scripts/env.sh && $USVIEW_PYTHON tests/data/make_seg_loss_golden.py
"""
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

OUT = Path(__file__).resolve().parent / "seg_loss"
STRIDES = (8, 16, 32)
REG_MAX = 16
NM = 32
GAINS = dict(box=7.5, cls=0.5, dfl=1.5)


# --------------------------------------------------------------------------------- box maths
def ciou(a, b, eps=1e-7):
    """Complete IoU of xyxy boxes a (.., 4) and b (.., 4) -> (.., 1); heights + eps; alpha no grad."""
    ax1, ay1, ax2, ay2 = a.chunk(4, -1)
    bx1, by1, bx2, by2 = b.chunk(4, -1)
    wa, ha = ax2 - ax1, ay2 - ay1 + eps
    wb, hb = bx2 - bx1, by2 - by1 + eps
    inter = (ax2.minimum(bx2) - ax1.maximum(bx1)).clamp_(0) * (ay2.minimum(by2) - ay1.maximum(by1)).clamp_(0)
    iou = inter / (wa * ha + wb * hb - inter + eps)
    enc_w = ax2.maximum(bx2) - ax1.minimum(bx1)
    enc_h = ay2.maximum(by2) - ay1.minimum(by1)
    diag2 = enc_w.pow(2) + enc_h.pow(2) + eps
    centre2 = ((bx1 + bx2 - ax1 - ax2).pow(2) + (by1 + by2 - ay1 - ay2).pow(2)) / 4
    v = (4 / math.pi**2) * ((wb / hb).atan() - (wa / ha).atan()).pow(2)
    with torch.no_grad():
        alpha = v / (v - iou + (1 + eps))
    return iou - (centre2 / diag2 + v * alpha)


def grid_anchors(sizes, strides):
    pts, st = [], []
    for (h, w), s in zip(sizes, strides):
        ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32) + 0.5,
                                torch.arange(w, dtype=torch.float32) + 0.5, indexing="ij")
        pts.append(torch.stack((xs, ys), -1).view(-1, 2))
        st.append(torch.full((h * w, 1), float(s)))
    return torch.cat(pts), torch.cat(st)


# ---------------------------------------------------------------------------------- assigner
@torch.no_grad()
def assign(pd_scores, pd_boxes, anchors, gt_labels, gt_boxes, gt_valid, topk=10, alpha=0.5, beta=6.0, eps=1e-9):
    """Task-aligned assignment. Returns labels, boxes, soft scores, fg mask (bool), GT index."""
    b, a, nc = pd_scores.shape
    m = gt_boxes.shape[1]
    # (1) anchor centres strictly inside each GT
    lt, rb = gt_boxes.view(-1, 1, 4).chunk(2, 2)
    d = torch.cat((anchors[None] - lt, rb - anchors[None]), 2).view(b, m, a, 4)
    inside = d.amin(3).gt_(eps)  # float (b, m, a)
    sel = (inside * gt_valid).bool()
    # (2) alignment metric on the selected pairs
    cls_score = torch.zeros(b, m, a)
    bi = torch.arange(b).view(-1, 1).expand(-1, m)
    cls_score[sel] = pd_scores[bi, :, gt_labels.squeeze(-1)][sel]
    iou = torch.zeros(b, m, a)
    pairs_pd = pd_boxes.unsqueeze(1).expand(-1, m, -1, -1)[sel]
    pairs_gt = gt_boxes.unsqueeze(2).expand(-1, -1, a, -1)[sel]
    iou[sel] = ciou(pairs_gt, pairs_pd).squeeze(-1).clamp_(0)
    metric = cls_score.pow(alpha) * iou.pow(beta)
    # (3) top-k anchors per GT (padding slots: every index 0 -> count > 1 -> dropped)
    _, idx = torch.topk(metric, topk, dim=-1, largest=True)
    idx.masked_fill_(~gt_valid.expand(-1, -1, topk).bool(), 0)
    count = torch.zeros(metric.shape, dtype=torch.int8)
    for k in range(topk):
        count.scatter_add_(-1, idx[:, :, k:k + 1], torch.ones_like(idx[:, :, :1], dtype=torch.int8))
    count.masked_fill_(count > 1, 0)
    pos = count.float() * inside * gt_valid
    # (4) an anchor claimed by several GTs keeps the one of highest IoU
    claims = pos.sum(-2)
    assign.conflicts = int((claims > 1).sum())
    several = (claims.unsqueeze(1) > 1).expand(-1, m, -1)
    best = torch.zeros_like(pos).scatter_(1, iou.argmax(1).unsqueeze(1), 1)
    pos = torch.where(several, best, pos).float()
    fg = pos.sum(-2)
    gt_idx = pos.argmax(-2)
    # (5) targets, soft scores normalised per GT
    flat = gt_idx + torch.arange(b).unsqueeze(-1) * m
    labels = gt_labels.long().flatten()[flat].clamp_(0)
    boxes = gt_boxes.view(-1, 4)[flat]
    scores = torch.zeros(b, a, nc, dtype=torch.int64).scatter_(2, labels.unsqueeze(-1), 1)
    scores = torch.where(fg[:, :, None].repeat(1, 1, nc) > 0, scores, 0)
    metric = metric * pos
    norm = (metric * (iou * pos).amax(-1, keepdim=True) / (metric.amax(-1, keepdim=True) + eps)).amax(-2)
    return labels, boxes, scores * norm.unsqueeze(-1), fg.bool(), gt_idx


# -------------------------------------------------------------------------------------- loss
def seg_loss(box_dist, cls_logits, coeffs, proto, gt, overlap, sizes):
    """Ultralytics 8.3.0 segmentation loss maths. Returns (total, items[box, seg, cls, dfl], assign io)."""
    bs, nc, a = cls_logits.shape
    _, _, mh, mw = proto.shape
    scores = cls_logits.permute(0, 2, 1).contiguous()
    distri = box_dist.permute(0, 2, 1).contiguous()
    pmask = coeffs.permute(0, 2, 1).contiguous()
    img_h, img_w = sizes[0][0] * STRIDES[0], sizes[0][1] * STRIDES[0]
    anchors, stride = grid_anchors(sizes, STRIDES)

    valid, gt_labels, gt_boxes = gt[..., :1], gt[..., 1:2].long(), gt[..., 2:]

    bins = torch.arange(REG_MAX, dtype=torch.float32)
    dist = distri.view(bs, a, 4, REG_MAX).softmax(3).matmul(bins)
    lt, rb = dist.chunk(2, -1)
    pboxes = torch.cat((anchors - lt, anchors + rb), -1)  # grid units

    a_in = (scores.detach().sigmoid(), pboxes.detach() * stride, anchors * stride, gt_labels, gt_boxes, valid)
    _, t_boxes, t_scores, fg, t_idx = assign(*a_in)
    t_sum = max(t_scores.sum(), 1)

    items = torch.zeros(4)
    items[2] = F.binary_cross_entropy_with_logits(scores, t_scores.float(), reduction="none").sum() / t_sum
    if fg.sum():
        w = t_scores.sum(-1)[fg].unsqueeze(-1)
        tb = t_boxes / stride
        items[0] = ((1.0 - ciou(pboxes[fg], tb[fg])) * w).sum() / t_sum
        x1y1, x2y2 = tb.chunk(2, -1)
        ltrb = torch.cat((anchors - x1y1, x2y2 - anchors), -1).clamp_(0, REG_MAX - 1 - 0.01)[fg]
        ltrb = ltrb.clamp_(0, REG_MAX - 1 - 0.01)
        left = ltrb.long()
        right = left + 1
        w_left = right - ltrb
        w_right = 1 - w_left
        logits = distri[fg].view(-1, REG_MAX)
        ce_l = F.cross_entropy(logits, left.view(-1), reduction="none").view(left.shape)
        ce_r = F.cross_entropy(logits, right.view(-1), reduction="none").view(left.shape)
        items[3] = ((ce_l * w_left + ce_r * w_right).mean(-1, keepdim=True) * w).sum() / t_sum

        norm = t_boxes / torch.tensor([img_w, img_h, img_w, img_h], dtype=torch.float32)
        area = (norm[..., 2] - norm[..., 0]) * (norm[..., 3] - norm[..., 1])
        mbox = norm * torch.tensor([mw, mh, mw, mh])
        seg = 0
        for i in range(bs):
            f = fg[i]
            if f.any():
                gm = (overlap[i] == (t_idx[i][f] + 1).view(-1, 1, 1)).float()
                logit = torch.einsum("in,nhw->ihw", pmask[i][f], proto[i])
                bce = F.binary_cross_entropy_with_logits(logit, gm, reduction="none")
                x1, y1, x2, y2 = torch.chunk(mbox[i][f][:, :, None], 4, 1)
                cols = torch.arange(mw, dtype=torch.float32)[None, None, :]
                rows = torch.arange(mh, dtype=torch.float32)[None, :, None]
                keep = (cols >= x1) * (cols < x2) * (rows >= y1) * (rows < y2)
                seg += ((bce * keep).mean(dim=(1, 2)) / area[i][f]).sum()
            else:
                seg += (proto * 0).sum() + (pmask * 0).sum()
        items[1] = seg / fg.sum()
    else:
        items[1] += (proto * 0).sum() + (pmask * 0).sum()
    items[0] *= GAINS["box"]
    items[1] *= GAINS["box"]
    items[2] *= GAINS["cls"]
    items[3] *= GAINS["dfl"]
    return items.sum() * bs, items.detach(), a_in, (t_scores, fg, t_idx, t_boxes)


# ------------------------------------------------------------------------------------ inputs
def ellipse(box_px, mh, mw, ratio):
    x1, y1, x2, y2 = [v / ratio for v in box_px]
    cx, cy, rx, ry = (x1 + x2) / 2, (y1 + y2) / 2, (x2 - x1) / 2, (y2 - y1) / 2
    ys, xs = np.mgrid[0:mh, 0:mw] + 0.5
    return ((xs - cx) / max(rx, 1e-6)) ** 2 + ((ys - cy) / max(ry, 1e-6)) ** 2 <= 1.0


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(2024)
    bs, nc, img_h, img_w = 3, 3, 96, 128
    sizes = [(img_h // s, img_w // s) for s in STRIDES]
    a = sum(h * w for h, w in sizes)
    mh, mw = img_h // 4, img_w // 4
    box_dist = torch.randn(bs, 4 * REG_MAX, a) * 1.5
    cls_logits = torch.randn(bs, nc, a) - 1.0
    coeffs = torch.randn(bs, NM, a)
    proto = torch.randn(bs, NM, mh, mw)

    per_image = [
        [(0, [10.0, 8.0, 70.0, 60.0]), (2, [40.0, 30.0, 110.0, 90.0]), (1, [50.0, 20.0, 80.0, 50.0])],
        [(1, [20.5, 40.25, 100.0, 85.0]), (0, [61.0, 61.0, 63.0, 63.0])],  # the second contains no centre
        [],
    ]
    m = max(len(x) for x in per_image)
    gt = torch.zeros(bs, m, 6)
    overlap = np.zeros((bs, mh, mw), dtype=np.int64)
    for i, insts in enumerate(per_image):
        masks = [ellipse(bx, mh, mw, 4) for _, bx in insts]
        order = sorted(range(len(insts)), key=lambda k: -int(masks[k].sum()))
        for k, j in enumerate(order):
            overlap[i][masks[j]] = k + 1
            gt[i, k] = torch.tensor([1.0, insts[j][0], *insts[j][1]])
    overlap_t = torch.from_numpy(overlap)

    box_dist.requires_grad_(True)
    total, items, a_in, a_out = seg_loss(box_dist, cls_logits, coeffs, proto, gt, overlap_t, sizes)
    total.backward()  # the graph must be complete

    save = lambda name, t: np.save(OUT / f"{name}.npy", t.detach().numpy() if torch.is_tensor(t) else t)
    save("box_dist", box_dist)
    save("cls_logits", cls_logits)
    save("mask_coeffs", coeffs)
    save("proto", proto)
    save("gt", gt)
    save("overlap", overlap)
    save("loss_items", items)
    save("loss_total", total.detach().view(1))
    for name, t in zip(["pd_scores", "pd_bboxes", "anc_points", "gt_labels", "gt_bboxes", "mask_gt"], a_in):
        save(f"assign_{name}", t.contiguous())
    t_scores, fg, t_idx, t_boxes = a_out
    save("assign_target_scores", t_scores.float())
    save("assign_fg_mask", fg.float())
    save("assign_target_gt_idx", t_idx)
    save("assign_target_bboxes", t_boxes)
    print("items [box, seg, cls, dfl]:", items.tolist(), "total:", total.item())
    print("foreground anchors per image:", fg.sum(1).tolist(), "conflicts resolved:", assign.conflicts)


if __name__ == "__main__":
    main()
