#!/usr/bin/env python3
"""Tables I and II of docs/seg-benchmark.md: every model under one protocol, evaluated with
`usview eval-seg` (exact fp32) on the test set and the special-case set (plus its lung-shadow,
low-contrast and dropout subsets), then mean +- sd over seeds per model.

  scripts/seg_tables.py --models runs/t1/models.json --out runs/t1/tables

models.json: [{"model": "YOLO11n-seg", "seed": 0, "weights": "weights/yolo11n-seg.safetensors",
               "done": "runs/x/summary.json"}, ...]   ("done": optional, skip the row until it exists)
Evaluations are cached as JSON in --out (delete a file to redo it). Standard library only.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

SETS = [
    ("test", "data/generated/seg-test.mcap", None),
    ("special", "data/generated/seg-special.mcap", None),
    ("special:lung_shadow", "data/generated/seg-special.mcap", "lung_shadow"),
    ("special:low_contrast", "data/generated/seg-special.mcap", "low_contrast"),
    ("special:dropout", "data/generated/seg-special.mcap", "dropout"),
]
CHAMBERS = [0, 1, 2, 3]  # RV, LV, RA, LA


def evaluate(usview, weights, data, artifact, out):
    if not out.exists():
        cmd = [usview, "eval-seg", "--weights", weights, "--data", data, "--threads", "1", "--json", str(out)]
        if artifact:
            cmd += ["--artifact", artifact]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            sys.exit(f"{' '.join(cmd)}: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}")
    return json.loads(out.read_text())


def row_values(m):
    f = m.get("failures", {})
    pc = f.get("per_class", [])
    ch = [sum(pc[c][k] for c in CHAMBERS if c < len(pc)) for k in range(3)]
    ap = {c["class_id"]: c.get("mask.AP50") for c in m["per_class"]}
    mean = lambda ids: statistics.mean(ap[i] or 0.0 for i in ids if i in ap)
    return {
        "chambers": mean(CHAMBERS),
        "valves": mean([4, 5]),
        "mAP50": m["mask.mAP50"],
        "mAP50-95": m["mask.mAP50_95"],
        "mIoU": m["mIoU"],
        "mDice": m["mDice"],
        "P": m["precision"],
        "R": m["recall"],
        "missed": ch[0],
        "wrong": ch[1],
        "dup": ch[2],
    }


def fmt(vals, key):
    xs = [v[key] for v in vals]
    if key in ("missed", "wrong", "dup"):
        mean = statistics.mean(xs)
        return f"{mean:.0f}" if len(xs) == 1 else f"{mean:.1f} ± {statistics.stdev(xs):.1f}"
    mean = statistics.mean(xs)
    return f"{mean:.3f}" if len(xs) == 1 else f"{mean:.3f} ± {statistics.stdev(xs):.3f}"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--usview", default="target/release/usview")
    a = p.parse_args()
    models = json.loads(Path(a.models).read_text())
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for m in models:
        done = m.get("done", m["weights"])  # a file that exists once training has finished
        if not Path(m["weights"]).exists() or not Path(done).exists():
            print(f"skip {m['model']} seed {m['seed']}: {done} missing (not trained yet)", file=sys.stderr)
            continue
        for set_name, data, artifact in SETS:
            tag = f"{m['model']}-s{m['seed']}-{set_name}".replace(" ", "_").replace(":", "_").replace("/", "_")
            ev = evaluate(a.usview, m["weights"], data, artifact, out / f"{tag}.json")
            results.setdefault(set_name, {}).setdefault(m["model"], []).append(
                {"seed": m["seed"], **row_values(ev), "per_class": ev["per_class"]}
            )
    lines = []
    keys = ["mAP50", "mAP50-95", "mIoU", "mDice", "P", "R", "chambers", "valves", "missed", "wrong", "dup"]
    tables_of = {m["model"]: m.get("tables", ["I"]) for m in models}
    for table, title in (("I", "Table I (models)"), ("II", "Table II (SRG ablation, full module first)")):
        lines.append(f"\n### {title}")
        for set_name, _, _ in SETS:
            rows = [(k, v) for k, v in results.get(set_name, {}).items() if table in tables_of.get(k, ["I"])]
            if not rows:
                continue
            lines.append(f"\n**{set_name}**\n")
            lines.append("| model | seeds | " + " | ".join(keys) + " |")
            lines.append("|---|---|" + "---|" * len(keys))
            for model, vals in rows:
                seeds = ",".join(str(v["seed"]) for v in vals)
                lines.append(f"| {model} | {seeds} | " + " | ".join(fmt(vals, k) for k in keys) + " |")
    lines.insert(
        0,
        "Mask metrics (`usview eval-seg`, exact fp32); mean ± sd over seeds where there are several. chambers /"
        " valves: mean mask AP50 of RV, LV, RA, LA / of MV, TV. missed / wrong / dup: failure modes on the four"
        " chambers (confident detections, mask IoU 0.5), summed over the set's images.",
    )
    text = "\n".join(lines) + "\n"
    (out / "tables.md").write_text(text)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    print(text)


if __name__ == "__main__":
    main()
