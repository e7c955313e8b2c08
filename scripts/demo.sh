#!/usr/bin/env bash
# The main job on the embedded synthetic NAVSIM-format world, end to end, with nothing downloaded:
# generate logs + images in NAVSIM's layout (the events world: stop gates and obstacles that only the cameras
# show), build the train and held-out test caches with the built-in tiny teacher, train the demo config for a
# few minutes on the CPU, evaluate on the held-out logs beside constant velocity, an ego-status MLP and the
# model itself with grey / other samples' crops (how much it relies on its cameras), with a NAVSIM-style score
# per scene kind and world event and pictures of the worst samples, and export a NAVSIM
# submission pickle and an attention-map picture.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
export PATH="$PWD/.venv/bin:$PATH"
OUT=${WAM_DEMO_OUT:-demo_out}
DATA="$OUT/data"
export OPENSCENE_DATA_ROOT="$DATA" NAVSIM_DEVKIT_ROOT="$DATA/navsim_devkit"

[ -f "$DATA/.demo_complete" ] || {
  wam-cache demo-data "$DATA" --logs 24 --frames-per-log 40 --seed 0
  touch "$DATA/.demo_complete"
}
for split in demo_train demo_test; do
  # Re-running resumes: done shards are skipped, a finished cache is left as it is.
  wam-cache build --split "$split" --out "$OUT/$split.zarr" --teacher tiny --teacher-option feature_dim=64
done
wam-cache verify "$OUT/demo_train.zarr"
wam-cache inspect "$OUT/demo_test.zarr" --render 0 --out "$OUT/sample0.png"

RUN="$OUT/run"
# A re-run continues the run (or leaves a finished one as it is): `run` refuses a folder with checkpoints
# unless --resume is given.
resume=(); [ -d "$RUN/checkpoints" ] && resume=(--resume)
wam-train run --config configs/demo.yaml --cache "$OUT/demo_train.zarr" --out "$RUN" "${resume[@]}"
wam-train plot "$RUN" --out "$OUT/loss_curves.png"
# The NAVSIM-style score (docs/driving_score.md) needs the test split's metric cache (seconds to make), and the
# worst samples of every scene kind are drawn into $OUT/worst/.
wam-cache metric-cache --split demo_test --out "$OUT/demo_test_metric_cache"
wam-train eval --checkpoint "$RUN" --cache "$OUT/demo_test.zarr" --fit-ego-baseline "$OUT/demo_train.zarr" \
  --metric-cache "$OUT/demo_test_metric_cache" --render-worst 3 --out "$OUT/worst"
wam-train predict --checkpoint "$RUN" --cache "$OUT/demo_test.zarr" --out "$OUT/submission.pkl"
wam-train visualize --checkpoint "$RUN" --cache "$OUT/demo_test.zarr" --out "$OUT/attention.png"
echo "demo finished: outputs in $OUT/"
