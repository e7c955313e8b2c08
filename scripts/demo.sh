#!/usr/bin/env bash
# The main job on the embedded synthetic NAVSIM-format world, end to end, with nothing downloaded.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
OUT=${WAM_DEMO_OUT:-demo_out}
export PATH="$PWD/.venv/bin:$PATH"
wam-cache demo-data "$OUT/data" --logs 6 --frames-per-log 40 --seed 0
