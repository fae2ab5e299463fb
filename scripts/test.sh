#!/usr/bin/env bash
# Run the test suite (and ruff). Creates .venv on first use.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
if [ ! -f .venv/.ntrl-ready ]; then
  bash scripts/setup.sh
fi
. .venv/bin/activate
# keep the sample cache inside the checkout so runs never touch the user's home in CI
export NTRL_CACHE="${NTRL_CACHE:-$root/.ntrl_cache}"
ruff check ntrl_core ntrl_ros tests scripts launch
bash scripts/check_colcon.sh
# last, so that pytest's summary closes the output
python -m pytest -q -p no:cacheprovider "$@" tests
