#!/usr/bin/env python3
"""How often the segmenter of an `acquire` run perceives a chamber, by its true area.

Reads run MCAPs (PyPI `mcap` + `mcap-protobuf-support`, no usview code): per frame, the
ground-truth label slice (/us/labels, codes 1 + class id) and the perceived features
(/anatomy/features: which chambers the loop counted as visible). For each chamber of c_in and each
bin of true area (pixels of the 256 x 256 frame), prints the fraction of frames where the loop
perceived it, with the count; chambers under 40 px (ideal perception's visibility threshold) that
were perceived anyway are counted as false visible. This is the measurement behind
`train.blind_spot` (docs/acquire.md, "Session 20").

Usage: seg_blind_spot.py RUN.mcap [RUN.mcap ...] [--bins 0,40,100,...]
"""
import argparse
import json
from collections import defaultdict

import numpy as np
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

C_IN = {"RV": 1, "LV": 2, "RA": 3, "LA": 4}  # label codes (1 + class id)


class JsonDecoderFactory(McapDecoderFactory):
    def decoder_for(self, message_encoding, schema):
        return (lambda data: json.loads(data)) if message_encoding == "json" else None


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--bins", default="40,100,130,160,190,220,260,320,640")
    a = ap.parse_args()
    edges = [float(x) for x in a.bins.split(",")] + [float("inf")]
    seen = defaultdict(lambda: np.zeros(len(edges) - 1))
    total = defaultdict(lambda: np.zeros(len(edges) - 1))
    false_visible = defaultdict(int)
    frames = 0
    for path in a.runs:
        features, labels = {}, {}
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[JsonDecoderFactory(), DecoderFactory()])
            for _, channel, message, decoded in reader.iter_decoded_messages(
                topics=["/anatomy/features", "/us/labels"]
            ):
                if channel.topic == "/us/labels":
                    labels[message.sequence] = np.frombuffer(decoded.data, np.uint8)
                else:
                    features[message.sequence] = decoded
        for seq, feat in features.items():
            if seq not in labels:
                continue
            frames += 1
            for name, code in C_IN.items():
                area = int((labels[seq] == code).sum())
                perceived = name in feat["visible"]
                if area < edges[0]:
                    false_visible[name] += perceived
                    continue
                b = int(np.searchsorted(edges, area, side="right")) - 1
                total[name][b] += 1
                seen[name][b] += perceived
    print(f"{frames} frames; true area bins (px of 256 x 256):", " ".join(f"{e:g}" for e in edges[:-1]) + "+")
    for name in C_IN:
        cells = " ".join(
            f"{s / t:4.2f}({int(t)})" if t else "   -(0)" for s, t in zip(seen[name], total[name])
        )
        print(f"{name}: perceived {cells}; false visible under {edges[0]:g} px: {false_visible[name]}")


if __name__ == "__main__":
    main()
