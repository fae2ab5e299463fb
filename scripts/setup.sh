#!/usr/bin/env bash
# Create .venv and install ntrl with its test extras. Idempotent: a second run only refreshes
# the editable install. torch goes in first so that no dependency pulls a different build.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
PY="${PYTHON:-python3}"
# The CPU build is what this project's machines carry; override for a CUDA machine,
# e.g. TORCH_SPEC="torch" or a different pin.
TORCH_SPEC="${TORCH_SPEC:-torch==2.13.0}"

if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
if ! python -c "import torch" 2>/dev/null; then
  echo "[setup] installing $TORCH_SPEC"
  python -m pip install --quiet "$TORCH_SPEC"
fi
echo "[setup] installing ntrl with test extras"
python -m pip install --quiet -e ".[test]"
touch .venv/.ntrl-ready
echo "[setup] done: $(python -c 'import torch; print("torch", torch.__version__)')"
