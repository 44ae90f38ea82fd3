#!/usr/bin/env bash
# Issue 13's measurements for the CPU this runs on, in one go (about 25 minutes on 2 cores), for
# its row of docs/benchmarks.md: the shipped SRG-YOLO at `--precision auto` against Ultralytics
# `predict` in the same runs, its mask mAP50 against exact, the closed loop's rate, and training
# images/s against Ultralytics.
#
#   scripts/cpu_row.sh OUT_DIR [TAG]         (TAG: file-name prefix, default from /proc/cpuinfo)
#
#  1. `bench seg --repeats 60 --threads 1`, three runs, and one at `--threads 2`;
#  2. `eval-seg --precision auto|exact --threads 2` on the test sets of docs/benchmarks.md
#     (phantoms 106-120: 100 near-A4C views, seed 31; 145 special-case views, seed 32);
#  3. `acquire --robot-sim` on shipped defaults, twice;
#  4. scripts/train_bench.sh at 1 and 2 threads.
# Then prints the row's figures. Needs the release binary (make build; $USVIEW_BIN) and the
# Ultralytics environment (README). Run it on an idle machine: it times, nothing else should run.
set -euo pipefail
out=${1:?usage: scripts/cpu_row.sh OUT_DIR [TAG]}
here=$(cd "$(dirname "$0")/.." && pwd)
bin=${USVIEW_BIN:-$here/target/release/usview}
[ -x "$bin" ] || { echo "cpu_row: $bin missing (make build)" >&2; exit 1; }
field() { grep -m1 "^$1[[:space:]]*:" /proc/cpuinfo | cut -d: -f2 | xargs; }
tag=${2:-cpu-f$(field "cpu family")m$(field model)}
mkdir -p "$out"
out=$(cd "$out" && pwd)
cd "$here"
echo "cpu_row: $(field "model name") (family $(field "cpu family") model $(field model)); writing $out/$tag-*" >&2

for r in 1 2 3; do
  "$bin" bench seg --repeats 60 --threads 1 --json "$out/$tag-seg-t1-$r.json" > "$out/$tag-seg-t1-$r.log"
done
"$bin" bench seg --repeats 60 --threads 2 --json "$out/$tag-seg-t2.json" > "$out/$tag-seg-t2.log"

sets=(near special)
[ -f "$out/near.mcap" ] || "$bin" simulate --phantom-seeds 106..120 --views near-a4c --count 100 --seed 31 --out "$out/near.mcap" > /dev/null
[ -f "$out/special.mcap" ] || "$bin" simulate --phantom-seeds 106..120 --views near-a4c --count 145 --special-case --seed 32 --out "$out/special.mcap" > /dev/null
for d in "${sets[@]}"; do
  for p in auto exact; do
    "$bin" eval-seg --weights weights/srg-yolo11n-seg.safetensors --data "$out/$d.mcap" --precision "$p" --threads 2 \
      --json "$out/$tag-eval-$d-$p.json" > /dev/null
  done
done

for r in 1 2; do
  rm -f "$out/$tag-acquire-$r.mcap"
  "$bin" acquire --robot-sim --out "$out/$tag-acquire-$r.mcap" --json "$out/$tag-acquire-$r.json" > /dev/null
done

scripts/train_bench.sh "$out/train" 1 2 > /dev/null
cp "$out/train/train-bench.json" "$out/$tag-train.json"

python3 - "$out" "$tag" <<'EOF'
import json, pathlib, sys
out, tag = pathlib.Path(sys.argv[1]), sys.argv[2]
load = lambda name: json.loads((out / f"{tag}-{name}.json").read_text())
print(f"{tag}:")
for name in ["seg-t1-1", "seg-t1-2", "seg-t1-3", "seg-t2"]:
    for row in load(name)["seg"]:
        if row["srg"]:
            # the variant `auto` ran as (session 39: recorded; before, read off its layout)
            auto = row.get("auto_variant") or next(k for k in ("fp32", "bf16") if row["auto"].startswith(k))
            u = row["usview"][auto]
            ratio = u["ratio_to_ultralytics"]
            before, after = row["ultralytics_predict_ms_before"], row["ultralytics_predict_ms_after"]
            print(f"  bench seg {name}: SRG-YOLO auto ({auto}) {u['ms']:.2f} ms, Ultralytics "
                  f"{before:.2f} / {after:.2f} ms, ratio {ratio:.2f}x ({u['ms'] / min(before, after):.2f}x "
                  "to the faster run)" + (" (target <= 0.5)" if "t1" in name else ""))
for d in ["near", "special"]:
    a, e = (load(f"eval-{d}-{p}")["mask.mAP50"] for p in ("auto", "exact"))
    print(f"  mask mAP50 {d}: auto {a:.3f}, exact {e:.3f} (target: within 0.01)")
for r in [1, 2]:
    j = load(f"acquire-{r}")
    print(f"  acquire {r}: {j['successes']}/{j['episodes']} at {j['loop_hz']:.1f} Hz, "
          f"threads {j['setup']['threads']} (target >= 30 Hz)")
t = load("train")["runs"]
for th in ["1", "2"]:
    u = t[f"ultralytics-fp32-{th}"]["images_per_sec"]
    for k, v in sorted(t.items()):
        if k.startswith("usview-") and k.endswith(f"-{th}"):
            print(f"  train {k}: {v['images_per_sec']:.2f} img/s against Ultralytics {u:.2f} ({v['images_per_sec'] / u:.2f}x)")
EOF
