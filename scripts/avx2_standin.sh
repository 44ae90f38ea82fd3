#!/usr/bin/env bash
# Runs a command as an AVX2-only CPU would run it, on a machine with AVX-512: the AVX2 stand-in of
# docs/benchmarks.md (sessions 31-32).
#
#   scripts/avx2_standin.sh COMMAND [ARGS...]
#   scripts/avx2_standin.sh target/release/usview bench seg --repeats 60 --threads 1
#
# It holds every vector unit the pipeline uses to AVX2: oneDNN (`ONEDNN_MAX_CPU_ISA`), ATen's
# kernels (`ATEN_CPU_CAPABILITY`), MKL (`MKL_ENABLE_INSTRUCTIONS`) and our own kernels
# (`USVIEW_MAX_SIMD`, src/util/simd.rs). usview then takes the decisions an AVX2-only CPU takes
# (`--precision auto` picks fp32, the 3x3 convolutions go to Winograd, the rest to the kept oneDNN
# primitives), and Ultralytics' PyTorch, run by `bench seg`, is held the same way. The AVX2 units
# are still this CPU's: compare ratios within one run, not times with a real AVX2-only machine.
set -euo pipefail
[ $# -gt 0 ] || { echo "usage: scripts/avx2_standin.sh COMMAND [ARGS...]" >&2; exit 2; }
if ! grep -qw avx2 /proc/cpuinfo; then
    echo "avx2_standin: this CPU has no AVX2; run the command as it is" >&2
    exit 2
fi
export ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 MKL_ENABLE_INSTRUCTIONS=AVX2 USVIEW_MAX_SIMD=avx2
exec "$@"
