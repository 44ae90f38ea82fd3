#!/usr/bin/env bash
# Creates (when missing) the PyTorch 2.13.0 environment that tch 0.26 links against, outside the
# repository, and exports what cargo needs. Source it: `. scripts/env.sh`.
# The environment also carries the independent Python readers used by the tests
# (nibabel, mcap, mcap-protobuf-support, numpy, scipy).
set -euo pipefail
USVIEW_TORCH_ENV="${USVIEW_TORCH_ENV:-$HOME/.cache/usview/torch-2.13.0}"
USVIEW_PY_PKGS=(torch==2.13.0 numpy scipy nibabel mcap==1.6.0 mcap-protobuf-support==0.6.0)
if ! "$USVIEW_TORCH_ENV/bin/python3" -c 'import torch, nibabel, mcap_protobuf, scipy; assert torch.__version__.startswith("2.13.0")' 2>/dev/null; then
  echo "usview setup: creating the PyTorch 2.13.0 environment in $USVIEW_TORCH_ENV (about 5 GB, a few minutes)" >&2
  mkdir -p "$(dirname "$USVIEW_TORCH_ENV")"
  python3 -m venv "$USVIEW_TORCH_ENV"
  "$USVIEW_TORCH_ENV/bin/pip" install --quiet --disable-pip-version-check "${USVIEW_PY_PKGS[@]}"
fi
export PATH="$USVIEW_TORCH_ENV/bin:$PATH"
export LIBTORCH_USE_PYTORCH=1
export USVIEW_PYTHON="$USVIEW_TORCH_ENV/bin/python3"
set +euo pipefail
