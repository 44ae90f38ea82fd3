#!/usr/bin/env python3
"""Independent reference for `usview fit-priors` (used by tests/fit_priors.rs).

Reads the `/us/labels` class maps and the `usview` geometry record of a dataset MCAP with the PyPI
`mcap` + `mcap-protobuf-support` readers, computes the A4C features of spec §3 with numpy (no
usview code) and fits the Gaussians of spec §4 (mean, population std). Only `a4c` frames are used.
Prints one JSON object {"dtheta": {pair: [mu, sigma, n]}, "dr": {...}, "alpha": {...}, "n_views": N}.

Usage: fit_priors_reference.py FILE.mcap
"""
import json
import sys

import numpy as np
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

CODES = {"RV": 1, "LV": 2, "RA": 3, "LA": 4}
PAIRS = [("LV", "RV"), ("LA", "RA"), ("LV", "LA"), ("RV", "RA")]


class Json(McapDecoderFactory):
    def decoder_for(self, enc, schema):
        return (lambda d: json.loads(d)) if enc == "json" else None


def main(path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), Json()])
        meta = {}
        for m in reader.iter_metadata():
            if m.name == "usview":
                meta = m.metadata
        h, w = int(meta["height"]), int(meta["width"])
        depth, half = float(meta["depth_mm"]), np.radians(float(meta["half_angle_deg"]))
        f.seek(0)
        reader = make_reader(f, decoder_factories=[DecoderFactory(), Json()])
        labels, views = {}, {}
        for _, channel, message, decoded in reader.iter_decoded_messages(topics=["/us/labels", "/dataset/sample"]):
            if channel.topic == "/us/labels":
                labels[message.sequence] = np.frombuffer(decoded.data, np.uint8).reshape(h, w)
            else:
                views[message.sequence] = decoded["view"]
    sz, sx = depth / h, 2 * depth * np.sin(half) / w
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    x, z = (jj + 0.5 - w / 2) * sx, (ii + 0.5) * sz
    r, theta = np.sqrt(x * x + z * z) / depth, np.arctan2(x, z)
    inside = (np.sqrt(x * x + z * z) <= depth) & (np.abs(theta) <= half)
    min_px = 40.0 * h * w / (256.0 * 256.0)
    samples = {"dtheta": {}, "dr": {}, "alpha": {}}
    n_views = 0
    for seq in sorted(labels):
        if views.get(seq) != "a4c":
            continue
        n_views += 1
        lab = labels[seq]
        feat = {}
        for name, c in CODES.items():
            m = (lab == c) & inside
            s = int(m.sum())
            feat[name] = (s, theta[m].mean() if s else 0.0, r[m].mean() if s else 0.0, s > 0 and s >= min_px)
        for a, b in PAIRS:
            if feat[a][3] and feat[b][3]:
                dt = (feat[a][1] - feat[b][1] + np.pi) % (2 * np.pi) - np.pi
                samples["dtheta"].setdefault(f"{a}-{b}", []).append(dt)
                samples["dr"].setdefault(f"{a}-{b}", []).append(feat[a][2] - feat[b][2])
        if feat["LV"][3]:
            for c in ("RV", "LA", "RA"):
                if feat[c][3]:
                    samples["alpha"].setdefault(c, []).append(feat[c][0] / feat["LV"][0])
    out = {k: {key: [float(np.mean(v)), float(np.std(v)), len(v)] for key, v in d.items()} for k, d in samples.items()}
    out["n_views"] = n_views
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1])
