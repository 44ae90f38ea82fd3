#!/usr/bin/env python3
"""Measures the numbers hard-coded in src/seg/srg/cost.rs (test
`flops_and_saved_bytes_match_pytorch_measurements`): matmul FLOPs (torch.utils.flop_counter) and the
bytes autograd saves for backward (torch.autograd.graph.saved_tensors_hooks, unique storages,
parameters and the module input excluded) of an fp32 PyTorch mirror of `Srg::forward_t`, op for op
(heads 4, nodes_hw 16, 31 x 31 table bias; weights and geometry random: only shapes matter).

Run: . scripts/env.sh && $USVIEW_PYTHON tests/data/measure_srg_cost.py
"""
import itertools

import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

PARAMS = []


def srg(x, c, glob, full, heads=4, nodes=16, bins=31):
    """The forward of src/seg/srg.rs, same ops in the same order."""
    b, _, h, w = x.shape
    d = max(c // 2, 1)
    hn, wn = min(nodes, h), min(nodes, w)
    n = hn * wn
    PARAMS.clear()

    def p(*shape):
        t = torch.randn(*shape, requires_grad=True)
        PARAMS.append(t.untyped_storage().data_ptr())
        return t

    w_g, w_a, w_b = p(c, c + 2 if glob else c), p(d, 2 * c + 2), p(1, d)
    w_v, w_o, table = p(heads * c, c), p(c, c), p(bins, bins)
    fuse_w, fuse_b, res_w, res_b = p(c, 2 * c, 1, 1), p(c), p(c, c, 1, 1), p(c)
    polar, offsets = torch.rand(n, 2), torch.rand(n, n, 2)
    index = torch.randint(0, bins * bins, (n, n))
    slope = torch.tensor([0.2])

    x_down = F.adaptive_avg_pool2d(x, (hn, wn)) if (hn, wn) != (h, w) else x
    g = x_down.flatten(2).transpose(1, 2)
    if glob:
        g = torch.cat([g, polar.expand(b, n, 2)], 2)
    xt = torch.relu(g @ w_g.t())
    ax = xt
    if full:
        u = xt @ w_a[:, :c].t()
        v = (xt @ w_a[:, c : 2 * c].t()).unsqueeze(1)
        pre = u.unsqueeze(2) + offsets @ w_a[:, 2 * c :].t()
        pre += v
        s = (F.prelu(pre, slope) @ w_b.t()).squeeze(-1) + table.flatten().take(index)
        ax = torch.softmax(s, -1) @ xt
    m = torch.relu(ax @ w_v.t()).view(b, n, heads, c).sum(2)
    y_down = (m @ w_o.t()).transpose(1, 2).reshape(b, c, hn, wn)
    z = F.conv2d(torch.cat([x_down, y_down], 1), fuse_w, fuse_b)
    if (hn, wn) != (h, w):
        z = F.interpolate(z, (h, w), mode="bilinear", align_corners=False)
    return z + F.conv2d(x, res_w, res_b)


def main():
    torch.manual_seed(0)
    print("(C, side, global, local, batch, matmul FLOPs, saved bytes)")
    for (c, side), glob, full, batch in itertools.product(
        ((64, 32), (128, 16), (256, 8), (16, 12)), (True, False), (True, False), (1, 3)
    ):
        x = torch.randn(batch, c, side, side, requires_grad=True)
        with FlopCounterMode(display=False) as counter:
            srg(x, c, glob, full)
        saved = {}

        def pack(t):
            saved[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            srg(x, c, glob, full)
        skip = set(PARAMS) | {x.untyped_storage().data_ptr()}
        kept = sum(v for ptr, v in saved.items() if ptr not in skip)
        print(f"({c}, {side}, {'On' if glob else 'Off'}, {'Full' if full else 'Identity'}, {batch}, "
              f"{counter.get_total_flops()}, {kept})")


if __name__ == "__main__":
    main()
