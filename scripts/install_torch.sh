#!/usr/bin/env bash
# Installs PyTorch into the venv: the CPU build unless a CUDA wheel index is given.
# usage: install_torch.sh PYTHON VERSION [INDEX_URL]
set -euo pipefail
py=$1; version=$2; index=${3:-}
if "$py" -c "import torch" 2>/dev/null; then exit 0; fi
if [ -n "$index" ]; then
  "$py" -m pip install -q "torch==$version" --index-url "$index"
elif "$py" -m pip download -q --no-deps -d "$(mktemp -d)" "torch==$version+cpu" >/dev/null 2>&1; then
  # A local or mirrored CPU wheel is available: take it (no multi-GB CUDA download).
  "$py" -m pip install -q "torch==$version+cpu" || "$py" -m pip install -q "torch==$version"
else
  "$py" -m pip install -q "torch==$version" --index-url https://download.pytorch.org/whl/cpu \
    || "$py" -m pip install -q "torch==$version"
fi
