"""The int8 lever of issue 13, measured per convolution (docs/benchmarks.md, "int8").

For every convolution of YOLO11n-seg (batch norm folded, as `--precision fp32` runs it) at its
input shape at 256 px: the fp32 convolution (channels-last, oneDNN, PyTorch's own CPU path) against
`quantized::conv2d` (quint8 activations, qint8 per-channel weights, prepacked) on one thread, and
the same with the quantize + dequantize an fp32 network pays around it. Median of 30 calls each.

    ~/.cache/usview/ultralytics/bin/python scripts/int8_lever.py [x86|fbgemm|onednn] [WEIGHTS]

Needs the Ultralytics environment of `usview bench seg` (its graph carries our weights).
"""
import os, sys, time, json
os.environ["OMP_NUM_THREADS"] = "1"
import torch, torch.nn as nn, torch.nn.functional as F
torch.set_num_threads(1)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import seg_parity as sp
from ultralytics import YOLO
from pathlib import Path
import tempfile
weights = sys.argv[2] if len(sys.argv) > 2 else "weights/yolo11n-seg.safetensors"
yolo = YOLO(str(sp.model_yaml(7, "n", tempfile.mkdtemp())))
sp.load_usview_into(yolo, weights)
m = yolo.model.fuse().eval()
shapes = []
def hook(mod, inp, out):
    shapes.append((mod, inp[0].shape))
hs = [c.register_forward_hook(hook) for c in m.modules() if isinstance(c, (nn.Conv2d, nn.ConvTranspose2d))]
x = torch.rand(1, 3, 256, 256)
with torch.no_grad(): m(x)
for h in hs: h.remove()
torch.backends.quantized.engine = sys.argv[1] if len(sys.argv) > 1 else "x86"
def t(fn, n=30):
    for _ in range(5): fn()
    ts = []
    for _ in range(n):
        a = time.perf_counter(); fn(); ts.append(time.perf_counter() - a)
    ts.sort(); return 1e3 * ts[n // 2]
tot_f, tot_q, tot_qd, flops = 0, 0, 0, 0
rows = []
with torch.no_grad():
    for mod, s in shapes:
        if isinstance(mod, nn.ConvTranspose2d):
            xi = torch.rand(s).contiguous(memory_format=torch.channels_last)
            tf = t(lambda: mod(xi)); rows.append(("convT", tuple(s), tf, None)); tot_f += tf; tot_q += tf; tot_qd += tf; continue
        xi = torch.rand(s).contiguous(memory_format=torch.channels_last)
        w = mod.weight.contiguous(memory_format=torch.channels_last)
        b = mod.bias
        tf = t(lambda: F.conv2d(xi, w, b, mod.stride, mod.padding, mod.dilation, mod.groups))
        qx = torch.quantize_per_tensor(xi, 1 / 255, 0, torch.quint8)
        scales = w.abs().amax(dim=(1, 2, 3)) / 127 + 1e-8
        qw = torch.quantize_per_channel(mod.weight, scales, torch.zeros_like(scales, dtype=torch.long), 0, torch.qint8)
        pk = torch.ops.quantized.conv2d_prepack(qw, b, list(mod.stride), list(mod.padding), list(mod.dilation), mod.groups)
        tq = t(lambda: torch.ops.quantized.conv2d(qx, pk, 0.05, 128))
        tqd = t(lambda: torch.ops.quantized.conv2d(torch.quantize_per_tensor(xi, 1 / 255, 0, torch.quint8), pk, 0.05, 128).dequantize())
        o = mod.out_channels; k = mod.kernel_size[0] * mod.kernel_size[1]
        hw = (s[2] // mod.stride[0]) * (s[3] // mod.stride[1])
        fl = 2 * hw * o * (s[1] // mod.groups) * k
        flops += fl
        rows.append((f"conv{mod.kernel_size[0]} g{mod.groups}", tuple(s), tf, tq))
        tot_f += tf; tot_q += tq; tot_qd += tqd
for r in rows:
    print(r)
print(json.dumps({"engine": torch.backends.quantized.engine, "convs": len(rows), "gflop": flops / 1e9, "fp32_ms": tot_f, "int8_ms": tot_q, "int8_with_q_dq_ms": tot_qd}))
