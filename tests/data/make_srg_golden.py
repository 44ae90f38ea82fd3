#!/usr/bin/env python3
"""Golden fixtures for tests/srg_golden.rs: the SRG module of the paper's Sec. II-A (docs/spec.md Sec. 8)
written DIRECTLY from the equations in plain PyTorch, unfactorised, in float64.

Independent of src/seg/srg: the node polar coordinates come from docs/spec.md Sec. 2 (letterbox of the
source image into the network input, pixel -> probe-frame point -> r, theta), and the local relation
scorer builds the full (B, N, N, 2C + 2) pairwise descriptor xi_pq and applies W_a to it:

    X_down = AdaptiveAvgPool(X_input, (H', W')),  G = X_down as (B, N, C)
    X~     = ReLU([G || P_g] W_g)   (global on; P_g = (r, theta))     X~ = ReLU(G W_g)   (global off)
    xi_pq  = [x~_p || x~_q || dtheta_pq || dr_pq]
    s_pq   = w_b^T LeakyReLU_0.2(W_a xi_pq)
    A      = softmax_q(s_pq + b_pq)    (local full)                   A = I              (local identity)
    M      = sum_h ReLU(A X~ W_h),   Y = M W_o
    X_out  = Upsample_bilinear(Conv1x1([X_down || Y_down])) + Conv1x1(X_input)

b_pq is the binned table (or the small MLP) documented in docs/srg.md. Weights are seeded random
(all non-zero, unlike the module's initialisation), float32-representable; the maths runs in
float64 and the outputs are stored as float32.

Writes tests/data/srg/:
  cases.json           one entry per case: name, channels, stride, and the `srg` config in the
                       crate's serde format
  weights.safetensors  every case's weights under `<name>.` with the crate's variable names
  <name>_x.npy  <name>_y.npy  <name>_polar.npy  (<name>_attn.npy for local = full)

Run: . scripts/env.sh && $USVIEW_PYTHON tests/data/make_srg_golden.py
"""
import json
import math
import struct
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

OUT = Path(__file__).resolve().parent / "srg"
ALPHA = 0.2

# A non-square source image letterboxed into the network input: 120 x 160 into 96 x 160 (stride 8,
# 12 x 20 cells) scales by 0.8 to 96 x 128 and pads 16 columns on each side.
SECTOR = {"height": 120, "width": 160, "depth_mm": 140.0, "half_angle_deg": 35.0}


# ------------------------------------------------------------------------------ geometry (spec 2)
def round_half_even(v):
    return float(np.round(v))


def letterbox(src_hw, dst_hw):
    """Ultralytics LetterBox(auto=False, scaleup=True): scale, padding top and left."""
    scale = min(dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1])
    resized = (min(round_half_even(src_hw[0] * scale), dst_hw[0]), min(round_half_even(src_hw[1] * scale), dst_hw[1]))
    pad_top = round_half_even((dst_hw[0] - resized[0]) / 2 - 0.1)
    pad_left = round_half_even((dst_hw[1] - resized[1]) / 2 - 0.1)
    return scale, pad_top, pad_left


def bin_centre(i, bins, length):
    """Centre of torch's adaptive-pooling bin i: [floor(i L / n), ceil((i + 1) L / n))."""
    start = (i * length) // bins
    end = -((-(i + 1) * length) // bins)
    return (start + end) / 2.0


def node_polar(feat_hw, nodes_hw, stride, sector):
    """(N, 2) float64 [r, theta] of the node centres, row-major."""
    h0, w0, depth = sector["height"], sector["width"], sector["depth_mm"]
    half = math.radians(sector["half_angle_deg"])
    sx, sz = 2.0 * depth * math.sin(half) / w0, depth / h0
    scale, pad_top, pad_left = letterbox((h0, w0), (feat_hw[0] * stride, feat_hw[1] * stride))
    out = []
    for i in range(nodes_hw[0]):
        row = (bin_centre(i, nodes_hw[0], feat_hw[0]) * stride - pad_top) / scale  # source, continuous
        for j in range(nodes_hw[1]):
            col = (bin_centre(j, nodes_hw[1], feat_hw[1]) * stride - pad_left) / scale
            # pixel (row i, col j) centre at x = (j + 0.5 - W/2) sx, z = (i + 0.5) sz
            x, z = (col - w0 / 2.0) * sx, row * sz
            out.append((math.hypot(x, z) / depth, math.atan2(x, z)))
    return np.array(out, dtype=np.float64)


def pair_offsets(polar):
    """(N, N, 2): dtheta_pq = atan2(sin(theta_p - theta_q), cos(...)), dr_pq = r_p - r_q."""
    r, th = polar[:, 0], polar[:, 1]
    diff = th[:, None] - th[None, :]
    return np.stack([np.arctan2(np.sin(diff), np.cos(diff)), r[:, None] - r[None, :]], axis=-1)


def table_bins(offsets, bins, sector):
    """Nearest of `bins` uniform bins over [-2 theta_h, 2 theta_h] (dtheta) and [-1, 1] (dr)."""
    max_dt = min(2.0 * math.radians(sector["half_angle_deg"]), math.pi)

    def binned(v, m):
        u = (np.clip(v, -m, m) / m + 1.0) / 2.0
        return np.clip(np.floor(u * (bins - 1) + 0.5), 0, bins - 1).astype(np.int64)

    return binned(offsets[..., 0], max_dt), binned(offsets[..., 1], 1.0)


# ------------------------------------------------------------------------------- the module
class Table(nn.Module):
    def __init__(self, bins):
        super().__init__()
        self.table = nn.Parameter(torch.zeros(bins, bins))


class Mlp(nn.Module):
    def __init__(self, hidden):
        super().__init__()
        self.fc1 = nn.Linear(2, hidden)
        self.fc2 = nn.Linear(hidden, 1, bias=False)


class SrgReference(nn.Module):
    def __init__(self, channels, cfg):
        super().__init__()
        c, self.cfg = channels, cfg
        self.c, self.d, self.heads = c, max(c // 2, 1), cfg["heads"]
        self.w_g = nn.Linear(c + 2 if cfg["global"] == "on" else c, c, bias=False)
        if cfg["local"] == "full":
            self.w_a = nn.Linear(2 * c + 2, self.d, bias=False)  # the paper's W_a: d x (2C + 2)
            self.w_b = nn.Linear(self.d, 1, bias=False)
            kind = cfg["bias"]["kind"]
            if kind == "table":
                self.bias = Table(cfg["bias"]["bins"])
            elif kind == "mlp":
                self.bias = Mlp(cfg["bias"]["hidden"])
        self.w_v = nn.Linear(c, self.heads * c, bias=False)  # rows h C .. (h + 1) C are W_h^T
        self.w_o = nn.Linear(c, c, bias=False)
        self.fuse = nn.Conv2d(2 * c, c, 1)
        self.res = nn.Conv2d(c, c, 1)

    def offset_bias(self, offsets, offsets64):
        kind = self.cfg["bias"]["kind"]
        if kind == "table":
            it, ir = table_bins(offsets64, self.cfg["bias"]["bins"], self.cfg["sector"])
            return self.bias.table[torch.from_numpy(it), torch.from_numpy(ir)]
        if kind == "mlp":
            return self.bias.fc2(torch.relu(self.bias.fc1(offsets))).squeeze(-1)
        return torch.zeros(offsets.shape[:2], dtype=offsets.dtype)

    def forward(self, x, stride):
        b, c, h, w = x.shape
        hn, wn = min(self.cfg["nodes_hw"], h), min(self.cfg["nodes_hw"], w)
        n = hn * wn
        x_down = F.adaptive_avg_pool2d(x, (hn, wn))
        g = x_down.flatten(2).transpose(1, 2)  # G: (B, N, C)
        # geometry in float64, then rounded to float32 as the crate stores it in the model dtype
        polar64 = node_polar((h, w), (hn, wn), stride, self.cfg["sector"])
        offsets64 = pair_offsets(polar64)
        polar = torch.from_numpy(polar64).to(torch.float32).to(x.dtype)  # P_g: (N, 2) [r, theta]
        if self.cfg["global"] == "on":
            g = torch.cat([g, polar.expand(b, n, 2)], dim=2)  # [G || P_g]: (B, N, C + 2)
        xt = torch.relu(self.w_g(g))  # X~: (B, N, C)

        attn = None
        if self.cfg["local"] == "full":
            offsets = torch.from_numpy(offsets64).to(torch.float32).to(x.dtype)  # (N, N, 2) [dtheta, dr]
            xp = xt[:, :, None, :].expand(b, n, n, c)  # X~^(p)_pq = x~_p
            xq = xt[:, None, :, :].expand(b, n, n, c)  # X~^(q)_pq = x~_q
            xi = torch.cat([xp, xq, offsets.expand(b, n, n, 2)], dim=-1)  # xi_pq: (B, N, N, 2C + 2)
            s = self.w_b(F.leaky_relu(self.w_a(xi), ALPHA)).squeeze(-1)  # s_pq: (B, N, N)
            attn = torch.softmax(s + self.offset_bias(offsets, offsets64), dim=-1)  # A: row-wise over q
            a = attn
        else:
            a = torch.eye(n, dtype=x.dtype).expand(b, n, n)  # A = I
        m = 0
        for hd in range(self.heads):
            w_h = self.w_v.weight[hd * c : (hd + 1) * c].t()  # W_h: C x C
            m = m + torch.relu(a @ (xt @ w_h))  # M^(h) = ReLU(A V^(h))
        y = m @ self.w_o.weight.t()  # Y = M W_o
        y_down = y.transpose(1, 2).reshape(b, c, hn, wn)
        z = self.fuse(torch.cat([x_down, y_down], dim=1))
        z = F.interpolate(z, size=(h, w), mode="bilinear", align_corners=False)
        return z + self.res(x), polar, attn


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


def randomise(module, seed):
    """Seeded float32 weights, all non-zero (incl. the table, fc2 and the residual conv)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in sorted(module.named_parameters()):
            fan_in = p.shape[1] if p.dim() > 1 else p.shape[0]
            bound = 1.0 if name == "bias.table" else 1.5 / math.sqrt(fan_in)
            p.copy_((torch.rand(p.shape, generator=gen, dtype=torch.float32) * 2 - 1) * bound)


CASES = [
    # name, global, local, bias, heads, nodes_hw, channels, stride, input (B, H, W)
    ("g1_full", "on", "full", {"kind": "table", "bins": 15}, 3, 8, 16, 8, (2, 12, 20)),
    ("g0_full", "off", "full", {"kind": "table", "bins": 15}, 3, 8, 16, 8, (2, 12, 20)),
    ("g1_id", "on", "identity", {"kind": "table", "bins": 15}, 3, 8, 16, 8, (2, 12, 20)),
    ("g0_id", "off", "identity", {"kind": "table", "bins": 15}, 3, 8, 16, 8, (2, 12, 20)),
    # MLP bias on a map smaller than the lattice (native size, no pooling or upsampling), stride 32
    ("g1_full_mlp_native", "on", "full", {"kind": "mlp", "hidden": 6}, 2, 8, 12, 32, (3, 3, 5)),
]


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    weights, manifest = {}, []
    for k, (name, glob, local, bias, heads, nodes_hw, c, stride, (b, h, w)) in enumerate(CASES):
        cfg = {"global": glob, "local": local, "heads": heads, "nodes_hw": nodes_hw, "bias": bias, "sector": SECTOR}
        ref = SrgReference(c, cfg)
        randomise(ref, 100 + k)
        for key, t in ref.state_dict().items():
            weights[f"{name}.{key}"] = t.clone()
        gen = torch.Generator().manual_seed(200 + k)
        x = torch.randn((b, c, h, w), generator=gen, dtype=torch.float32)
        with torch.no_grad():
            y, polar, attn = ref.double()(x.double(), stride)
        np.save(OUT / f"{name}_x.npy", x.numpy())
        np.save(OUT / f"{name}_y.npy", y.float().numpy())
        np.save(OUT / f"{name}_polar.npy", polar.float().numpy())
        if attn is not None:
            np.save(OUT / f"{name}_attn.npy", attn.float().numpy())
        manifest.append({"name": name, "channels": c, "stride": stride, "srg": cfg})
        print(f"{name}: x {tuple(x.shape)} -> y {tuple(y.shape)}, |y|max {y.abs().max().item():.3f}")
    save_safetensors(OUT / "weights.safetensors", weights)
    (OUT / "cases.json").write_text(json.dumps(manifest, indent=1) + "\n")


if __name__ == "__main__":
    main()
