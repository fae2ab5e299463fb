#!/usr/bin/env bash
# The main job: plan in a maze and a cluttered 3D scene with the shipped trained fields, write
# the maze contour figure, and print a results table. `scripts/demo.sh --retrain` trains the
# fields first (with the defaults, 500 epochs: about 25-30 minutes a scene on a 2-core CPU)
# instead of using pretrained/.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
if [ ! -f .venv/.ntrl-ready ]; then
  bash scripts/setup.sh
fi
. .venv/bin/activate
export NTRL_CACHE="${NTRL_CACHE:-$root/.ntrl_cache}"
python scripts/demo.py "$@"
