#!/usr/bin/env python3
"""Golden fixtures for tests/seg_golden.rs (YOLO11-seg blocks against an independent PyTorch build).

The reference modules below are written here in plain PyTorch from the Ultralytics 8.3.0 layer
definitions (no ultralytics import); their attribute names give the Ultralytics state-dict keys,
which are also the tch VarStore paths of src/seg.

Writes tests/data/seg/:
  weights.safetensors  seeded random weights (incl. random BN statistics) of every block, each
                       under a prefix: c3k2_f. c3k2_t. c2psa. attn. segment.
  <block>_x.npy, <block>_y.npy        eval-mode input and output
  c3k2_f_train_*.npy                  train-mode output and updated BN running statistics
  segment_*.npy                       P3/P4/P5 inputs, raw head outputs, decoded inference tensor
  yolo_n_*.npy                        the full YOLO11n-seg graph (nc = 7) on a 64x96 input, with
                                      weights from `pattern_fill` (reproduced in Rust, not stored)

Run: . scripts/env.sh && $USVIEW_PYTHON tests/data/make_seg_golden.py
"""
import copy
import json
import math
import struct
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

OUT = Path(__file__).resolve().parent / "seg"
STRIDES = (8, 16, 32)
REG_MAX = 16


# ---------------------------------------------------------------------------------------- blocks
class Conv(nn.Module):
    """Conv2d (no bias, same padding) -> BatchNorm(eps 1e-3, momentum 0.03) -> SiLU or identity."""

    def __init__(self, c1, c2, k=1, s=1, g=1, act=True):
        super().__init__()
        self.conv = nn.Conv2d(c1, c2, k, s, k // 2, groups=g, bias=False)
        self.bn = nn.BatchNorm2d(c2, eps=1e-3, momentum=0.03)
        self.act = act

    def forward(self, x):
        y = self.bn(self.conv(x))
        return F.silu(y) if self.act else y


def dw_conv(c1, c2, k, act=True):
    return Conv(c1, c2, k, 1, g=math.gcd(c1, c2), act=act)


class Bottleneck(nn.Module):
    def __init__(self, c1, c2, shortcut=True, k=(3, 3), e=0.5):
        super().__init__()
        hidden = int(c2 * e)
        self.cv1 = Conv(c1, hidden, k[0])
        self.cv2 = Conv(hidden, c2, k[1])
        self.add = shortcut and c1 == c2

    def forward(self, x):
        y = self.cv2(self.cv1(x))
        return x + y if self.add else y


class C3k(nn.Module):
    def __init__(self, c1, c2, n=2, shortcut=True, e=0.5, k=3):
        super().__init__()
        h = int(c2 * e)
        self.cv1 = Conv(c1, h)
        self.cv2 = Conv(c1, h)
        self.cv3 = Conv(2 * h, c2)
        self.m = nn.Sequential(*[Bottleneck(h, h, shortcut, (k, k), 1.0) for _ in range(n)])

    def forward(self, x):
        return self.cv3(torch.cat([self.m(self.cv1(x)), self.cv2(x)], 1))


class C3k2(nn.Module):
    def __init__(self, c1, c2, n=1, c3k=False, e=0.5, shortcut=True):
        super().__init__()
        self.c = int(c2 * e)
        self.cv1 = Conv(c1, 2 * self.c)
        self.cv2 = Conv((2 + n) * self.c, c2)
        self.m = nn.ModuleList(
            [C3k(self.c, self.c, 2, shortcut) if c3k else Bottleneck(self.c, self.c, shortcut) for _ in range(n)]
        )

    def forward(self, x):
        ys = list(self.cv1(x).chunk(2, 1))
        for block in self.m:
            ys.append(block(ys[-1]))
        return self.cv2(torch.cat(ys, 1))


class SPPF(nn.Module):
    def __init__(self, c1, c2, k=5):
        super().__init__()
        h = c1 // 2
        self.cv1 = Conv(c1, h)
        self.cv2 = Conv(4 * h, c2)
        self.k = k

    def forward(self, x):
        ys = [self.cv1(x)]
        for _ in range(3):
            ys.append(F.max_pool2d(ys[-1], self.k, 1, self.k // 2))
        return self.cv2(torch.cat(ys, 1))


class Attention(nn.Module):
    def __init__(self, dim, num_heads, attn_ratio=0.5):
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.key_dim = int(self.head_dim * attn_ratio)
        self.qkv = Conv(dim, dim + 2 * self.key_dim * num_heads, act=False)
        self.proj = Conv(dim, dim, act=False)
        self.pe = Conv(dim, dim, 3, g=dim, act=False)

    def forward(self, x):
        b, c, h, w = x.shape
        qkv = self.qkv(x).view(b, self.num_heads, 2 * self.key_dim + self.head_dim, h * w)
        q, k, v = qkv.split([self.key_dim, self.key_dim, self.head_dim], dim=2)
        attn = ((q.transpose(-2, -1) @ k) * self.key_dim**-0.5).softmax(dim=-1)
        y = (v @ attn.transpose(-2, -1)).view(b, c, h, w) + self.pe(v.reshape(b, c, h, w))
        return self.proj(y)


class PSABlock(nn.Module):
    def __init__(self, c, attn_ratio=0.5, num_heads=4, shortcut=True):
        super().__init__()
        self.attn = Attention(c, num_heads, attn_ratio)
        self.ffn = nn.Sequential(Conv(c, 2 * c), Conv(2 * c, c, act=False))
        self.add = shortcut

    def forward(self, x):
        x = x + self.attn(x) if self.add else self.attn(x)
        return x + self.ffn(x) if self.add else self.ffn(x)


class C2PSA(nn.Module):
    def __init__(self, c1, c2, n=1, e=0.5):
        super().__init__()
        assert c1 == c2
        self.c = int(c1 * e)
        self.cv1 = Conv(c1, 2 * self.c)
        self.cv2 = Conv(2 * self.c, c1)
        self.m = nn.Sequential(*[PSABlock(self.c, 0.5, self.c // 64) for _ in range(n)])

    def forward(self, x):
        a, b = self.cv1(x).split((self.c, self.c), dim=1)
        return self.cv2(torch.cat([a, self.m(b)], 1))


class DFL(nn.Module):
    def __init__(self, c1=REG_MAX):
        super().__init__()
        self.conv = nn.Conv2d(c1, 1, 1, bias=False).requires_grad_(False)
        self.conv.weight.data[:] = torch.arange(c1, dtype=torch.float).view(1, c1, 1, 1)
        self.c1 = c1

    def forward(self, x):
        b, _, a = x.shape
        return self.conv(x.view(b, 4, self.c1, a).transpose(2, 1).softmax(1)).view(b, 4, a)


class Proto(nn.Module):
    def __init__(self, c1, c_, c2):
        super().__init__()
        self.cv1 = Conv(c1, c_, 3)
        self.upsample = nn.ConvTranspose2d(c_, c_, 2, 2, 0, bias=True)
        self.cv2 = Conv(c_, c_, 3)
        self.cv3 = Conv(c_, c2)

    def forward(self, x):
        return self.cv3(self.cv2(self.upsample(self.cv1(x))))


class Segment(nn.Module):
    """YOLO11 Detect (DWConv class branch) + mask coefficients + Proto; returns raw and decoded."""

    def __init__(self, nc, nm, npr, ch):
        super().__init__()
        self.nc, self.nm = nc, nm
        c2 = max(16, ch[0] // 4, 4 * REG_MAX)
        c3 = max(ch[0], min(nc, 100))
        c4 = max(ch[0] // 4, nm)
        self.cv2 = nn.ModuleList(
            nn.Sequential(Conv(x, c2, 3), Conv(c2, c2, 3), nn.Conv2d(c2, 4 * REG_MAX, 1)) for x in ch
        )
        self.cv3 = nn.ModuleList(
            nn.Sequential(
                nn.Sequential(dw_conv(x, x, 3), Conv(x, c3, 1)),
                nn.Sequential(dw_conv(c3, c3, 3), Conv(c3, c3, 1)),
                nn.Conv2d(c3, nc, 1),
            )
            for x in ch
        )
        self.dfl = DFL(REG_MAX)
        self.proto = Proto(ch[0], npr, nm)
        self.cv4 = nn.ModuleList(nn.Sequential(Conv(x, c4, 3), Conv(c4, c4, 3), nn.Conv2d(c4, nm, 1)) for x in ch)

    def forward(self, xs):
        p = self.proto(xs[0])
        b = p.shape[0]
        mc = torch.cat([self.cv4[i](x).view(b, self.nm, -1) for i, x in enumerate(xs)], 2)
        per_level = [torch.cat([self.cv2[i](x), self.cv3[i](x)], 1) for i, x in enumerate(xs)]
        x_cat = torch.cat([y.view(b, 4 * REG_MAX + self.nc, -1) for y in per_level], 2)
        box, cls = x_cat.split((4 * REG_MAX, self.nc), 1)
        anchors, strides = make_anchors([y.shape[2:] for y in per_level])
        lt, rb = self.dfl(box).chunk(2, 1)
        a = anchors.T.unsqueeze(0)
        x1y1, x2y2 = a - lt, a + rb
        dbox = torch.cat([(x1y1 + x2y2) / 2, x2y2 - x1y1], 1) * strides.T
        pred = torch.cat([dbox, cls.sigmoid(), mc], 1)
        return {"box_dist": box, "cls": cls, "mc": mc, "proto": p, "pred": pred}


def make_anchors(sizes):
    points, strides = [], []
    for (h, w), s in zip(sizes, STRIDES):
        sy, sx = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
        points.append(torch.stack([sx, sy], -1).view(-1, 2))
        strides.append(torch.full((h * w, 1), float(s)))
    return torch.cat(points).float(), torch.cat(strides).float()


# ---------------------------------------------------------------------------------------- model
def make_divisible(x, d=8):
    return math.ceil(x / d) * d


class YoloSeg(nn.Module):
    """YOLO11-seg layers 0-23 (yolo11-seg.yaml), routing written out by hand."""

    SCALES = {"n": (0.50, 0.25, 1024), "s": (0.50, 0.50, 1024)}

    def __init__(self, nc, scale="n"):
        super().__init__()
        depth, width, max_ch = self.SCALES[scale]
        ch = lambda c: make_divisible(min(c, max_ch) * width)  # noqa: E731
        n = max(round(2 * depth), 1)
        c = [ch(64), ch(128), ch(256), ch(256), ch(512), ch(512), ch(512), ch(1024), ch(1024), ch(1024), ch(1024)]
        c13, c16, c17, c19, c20, c22 = ch(512), ch(256), ch(256), ch(512), ch(512), ch(1024)
        layers = [
            Conv(3, c[0], 3, 2),
            Conv(c[0], c[1], 3, 2),
            C3k2(c[1], c[2], n, False, 0.25),
            Conv(c[2], c[3], 3, 2),
            C3k2(c[3], c[4], n, False, 0.25),
            Conv(c[4], c[5], 3, 2),
            C3k2(c[5], c[6], n, True),
            Conv(c[6], c[7], 3, 2),
            C3k2(c[7], c[8], n, True),
            SPPF(c[8], c[9], 5),
            C2PSA(c[9], c[10], n),
            nn.Upsample(scale_factor=2, mode="nearest"),
            nn.Identity(),  # concat [-1, 6]
            C3k2(c[10] + c[6], c13, n, False),
            nn.Upsample(scale_factor=2, mode="nearest"),
            nn.Identity(),  # concat [-1, 4]
            C3k2(c13 + c[4], c16, n, False),
            Conv(c16, c17, 3, 2),
            nn.Identity(),  # concat [-1, 13]
            C3k2(c17 + c13, c19, n, False),
            Conv(c19, c20, 3, 2),
            nn.Identity(),  # concat [-1, 10]
            C3k2(c20 + c[10], c22, n, True),
            Segment(nc, 32, ch(256), (c16, c19, c22)),
        ]
        self.model = nn.ModuleList(layers)

    def forward(self, x):
        m = self.model
        x = m[2](m[1](m[0](x)))
        x4 = m[4](m[3](x))
        x6 = m[6](m[5](x4))
        x10 = m[10](m[9](m[8](m[7](x6))))
        x13 = m[13](torch.cat([m[11](x10), x6], 1))
        x16 = m[16](torch.cat([m[14](x13), x4], 1))
        x19 = m[19](torch.cat([m[17](x16), x13], 1))
        x22 = m[22](torch.cat([m[20](x19), x10], 1))
        return m[23]([x16, x19, x22])


# ----------------------------------------------------------------------------------- weights
def randomize(module, gen):
    """Seeded weights everywhere, including BN statistics (so eval mode really uses them)."""
    with torch.no_grad():
        for name, t in module.state_dict().items():
            if name.endswith("num_batches_tracked") or name.endswith("dfl.conv.weight"):
                continue
            if name.endswith("running_var"):
                t.copy_(torch.rand(t.shape, generator=gen) * 1.5 + 0.5)
            elif name.endswith("running_mean") or name.endswith("bias"):
                t.copy_(torch.randn(t.shape, generator=gen) * 0.1)
            elif name.endswith("bn.weight"):
                t.copy_(torch.rand(t.shape, generator=gen) + 0.5)
            else:  # conv weights: U(±sqrt(3/fan_in)), unit-variance-preserving
                fan_in = t.shape[1] * t[0, 0].numel()
                bound = math.sqrt(3.0 / fan_in)
                t.copy_((torch.rand(t.shape, generator=gen) * 2 - 1) * bound)


MASK64 = (1 << 64) - 1


def splitmix64(x):
    """SplitMix64 finaliser on a uint64 array (wrapping arithmetic), as in tests/seg_golden.rs."""
    x = x + np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def pattern_uniform(k, numel):
    """numel values in [-1, 1) for the k-th tensor (sorted by name)."""
    j = np.arange(numel, dtype=np.uint64)
    bits = splitmix64((np.uint64(k) << np.uint64(32)) | j) >> np.uint64(11)
    return bits.astype(np.float64) / float(1 << 53) * 2.0 - 1.0


def pattern_value(name, shape, u):
    """Map uniform u in [-1, 1) to a tensor's values by its role (shared with the Rust test)."""
    if name.endswith("running_var"):
        return 1.0 + 0.5 * u
    if name.endswith("running_mean") or name.endswith("bias"):
        return 0.1 * u
    if name.endswith("bn.weight"):
        return 1.0 + 0.25 * u
    fan_in = shape[1] * int(np.prod(shape[2:]))
    return u * math.sqrt(6.0 / fan_in)


def pattern_fill(module):
    with torch.no_grad():
        sd = module.state_dict()
        names = sorted(n for n in sd if not n.endswith("num_batches_tracked"))
        for k, name in enumerate(names):
            if name.endswith("dfl.conv.weight"):
                continue
            t = sd[name]
            vals = pattern_value(name, tuple(t.shape), pattern_uniform(k, t.numel())).astype(np.float32)
            t.copy_(torch.from_numpy(vals.reshape(t.shape)))


# --------------------------------------------------------------------------------------- files
def save_safetensors(path, tensors):
    header, blobs, offset = {}, [], 0
    for name in sorted(tensors):
        arr = np.ascontiguousarray(tensors[name].detach().cpu().numpy(), dtype="<f4")
        blob = arr.tobytes()
        header[name] = {"dtype": "F32", "shape": list(arr.shape), "data_offsets": [offset, offset + len(blob)]}
        blobs.append(blob)
        offset += len(blob)
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for blob in blobs:
            f.write(blob)


def state(prefix, module):
    sd = module.state_dict()
    return {f"{prefix}.{k}": v.clone() for k, v in sd.items() if not k.endswith("num_batches_tracked")}


def npy(name, t):
    np.save(OUT / f"{name}.npy", np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float32))


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(20250611)
    weights = {}

    blocks = {
        "c3k2_f": (C3k2(32, 64, n=2, c3k=False, e=0.25), (2, 32, 8, 7)),
        "c3k2_t": (C3k2(48, 48, n=2, c3k=True, e=0.5), (2, 48, 8, 6)),
        "c2psa": (C2PSA(128, 128, n=1), (2, 128, 4, 6)),
        "attn": (Attention(64, num_heads=2), (2, 64, 5, 4)),
    }
    for prefix, (module, shape) in blocks.items():
        randomize(module, gen)
        module.eval()
        x = torch.randn(shape, generator=gen)
        with torch.no_grad():
            y = module(x)
        npy(f"{prefix}_x", x)
        npy(f"{prefix}_y", y)
        weights.update(state(prefix, module))

    # Train mode: batch statistics and the momentum-0.03 running-stat update (on a copy, so the
    # saved weights keep the eval statistics).
    c3k2_f = copy.deepcopy(blocks["c3k2_f"][0])
    x = torch.from_numpy(np.load(OUT / "c3k2_f_x.npy"))
    c3k2_f.train()
    with torch.no_grad():
        npy("c3k2_f_train_y", c3k2_f(x))
    npy("c3k2_f_train_cv1_bn_running_mean", c3k2_f.cv1.bn.running_mean)
    npy("c3k2_f_train_m_1_cv2_bn_running_var", c3k2_f.m[1].cv2.bn.running_var)

    seg = Segment(nc=3, nm=32, npr=16, ch=(16, 16, 24))
    randomize(seg, gen)
    seg.eval()
    feats = [torch.randn((2, c, h, w), generator=gen) for c, (h, w) in zip((16, 16, 24), ((8, 6), (4, 3), (2, 2)))]
    with torch.no_grad():
        out = seg(feats)
    for i, f in enumerate(feats):
        npy(f"segment_p{i + 3}", f)
    for k, v in out.items():
        npy(f"segment_{k}", v)
    weights.update(state("segment", seg))

    save_safetensors(OUT / "weights.safetensors", weights)

    model = YoloSeg(nc=7, scale="n")
    n_params = sum(p.numel() for p in model.parameters())
    pattern_fill(model)
    model.eval()
    x = torch.rand((1, 3, 64, 96), generator=gen)
    with torch.no_grad():
        out = model(x)
    npy("yolo_n_x", x)
    for k in ("pred", "proto", "box_dist", "cls"):
        npy(f"yolo_n_{k}", out[k])

    total = sum(p.stat().st_size for p in OUT.iterdir())
    print(f"YOLO11n-seg (nc=7) reference parameters: {n_params}")
    print(f"pred range [{out['pred'].min():.3g}, {out['pred'].max():.3g}], proto std {out['proto'].std():.3g}")
    print(f"wrote {len(list(OUT.iterdir()))} files, {total / 1e6:.2f} MB, to {OUT}")


if __name__ == "__main__":
    main()
