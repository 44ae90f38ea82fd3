#!/usr/bin/env bash
# Training throughput, usview against Ultralytics on the same CPU, data and batch (issue 13 'Also').
#
#   scripts/train_bench.sh OUT_DIR [THREADS...]        (default threads: 1 2)
#
# 415 near-A4C views of the training phantoms (`simulate --seed 1`), YOLO11n-seg at 256 px, batch 8,
# one epoch with mosaic, no warm-up, no validation. usview: configs/seg-n.toml with close_mosaic = 0,
# warmup_epochs = 0, nominal_batch = 64 (Ultralytics' nbs), fp32 and, where the CPU has AVX-512 BF16,
# bf16. Ultralytics 8.4.190: scripts/seg_parity.py train on the export-yolo folder of the same views.
# Needs the release binary ($USVIEW_BIN, default target/release/usview) and the Ultralytics
# environment (~/.cache/usview/ultralytics, or $USVIEW_ULTRALYTICS_PYTHON). Run it on an idle machine: it times, nothing else should run.
# Writes OUT_DIR/train-bench.json (images/s per run) and prints it.
# USVIEW_BENCH_DEVICE=cuda:0 runs both on that GPU instead (usview fp32 and bf16, Ultralytics fp32
# without AMP); the threads then only set the CPU side's.
set -euo pipefail
out=${1:?usage: scripts/train_bench.sh OUT_DIR [THREADS...]}
shift
threads=("$@")
[ ${#threads[@]} -eq 0 ] && threads=(1 2)
here=$(cd "$(dirname "$0")/.." && pwd)
bin=${USVIEW_BIN:-$here/target/release/usview}
py=${USVIEW_ULTRALYTICS_PYTHON:-$HOME/.cache/usview/ultralytics/bin/python}
[ -x "$bin" ] || { echo "train_bench: $bin missing (make build)" >&2; exit 1; }
[ -x "$py" ] || { echo "train_bench: no Ultralytics Python at $py" >&2; exit 1; }
mkdir -p "$out"
out=$(cd "$out" && pwd)

[ -f "$out/views.mcap" ] || "$bin" simulate --phantom-seeds 1..12 --views near-a4c --count 415 --seed 1 --out "$out/views.mcap"
if [ ! -f "$out/yolo/data.yaml" ]; then
  "$bin" export-yolo --data "$out/views.mcap" --out "$out/yolo" --split train
  # Ultralytics checks that a val split exists even with val=False; the same views, never read
  "$bin" export-yolo --data "$out/views.mcap" --out "$out/yolo" --split val
fi
sed -e 's/^close_mosaic *=.*/close_mosaic = 0/' -e 's/^warmup_epochs *=.*/warmup_epochs = 0/' \
    -e 's/^nominal_batch *=.*/nominal_batch = 64/' "$here/configs/seg-n.toml" > "$out/seg-n-bench.toml"
for k in close_mosaic warmup_epochs nominal_batch; do
  grep -q "^$k = " "$out/seg-n-bench.toml" || { echo "train_bench: $k not set in the config copy" >&2; exit 1; }
done

device=${USVIEW_BENCH_DEVICE:-cpu}
precisions=(fp32)
if [ "$device" != cpu ] || grep -q avx512_bf16 /proc/cpuinfo; then precisions+=(bf16); fi
for t in "${threads[@]}"; do
  for p in "${precisions[@]}"; do
    rm -rf "$out/usview-$p-$t"
    "$bin" train-seg --config "$out/seg-n-bench.toml" --data "$out/views.mcap" --out "$out/usview-$p-$t" \
      --epochs 1 --batch 8 --seed 0 --precision "$p" --threads "$t" --device "$device" --json "$out/usview-$p-$t.json" > /dev/null
  done
  rm -rf "$out/ultralytics-$t"
  "$py" "$here/scripts/seg_parity.py" train --data "$out/yolo/data.yaml" --epochs 1 --batch 8 --threads "$t" --device "$device" \
    --out "$out/ultralytics-$t" --set close_mosaic=0 --set val=False --set warmup_epochs=0 > /dev/null
done

python3 - "$out" "$device" "${threads[@]}" <<'EOF'
import json, pathlib, sys
out = pathlib.Path(sys.argv[1])
cpu = {}
for line in open("/proc/cpuinfo"):
    k, _, v = line.partition(":")
    k = k.strip()
    if k in ("model name", "cpu family", "model") and k not in cpu:
        cpu[k] = v.strip()
    if k == "flags":
        flags = v.split()
        cpu["flags"] = [f for f in ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]
        break
res = {"cpu": cpu, "device": sys.argv[2], "runs": {}}
for t in sys.argv[3:]:
    for f in sorted(out.glob(f"usview-*-{t}.json")):
        d = json.loads(f.read_text())
        res["runs"][f.stem] = {"images_per_sec": d["train_images_per_sec"], "wall_secs": d["wall_secs"]}
    u = json.loads((out / f"ultralytics-{t}" / "parity_summary.json").read_text())
    res["runs"][f"ultralytics-fp32-{t}"] = {"images_per_sec": u["train_images_per_sec"],
                                             "ultralytics": u["ultralytics"], "torch": u["torch"]}
(out / "train-bench.json").write_text(json.dumps(res, indent=1))
print(json.dumps(res, indent=1))
EOF
