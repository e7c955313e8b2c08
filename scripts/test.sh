#!/usr/bin/env bash
# Sets up (or reuses) .venv with the test extras, lints the tree with ruff and type-checks the packages with
# mypy (both configured in pyproject.toml; mypy's incremental cache in .mypy_cache keeps a re-run to a second
# or two), then runs the whole test suite and lists its 20 slowest tests. A lint or type error fails the
# script before any test runs. Arguments go to pytest: `bash scripts/test.sh -m "not slow"` is the fast lane.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh test
.venv/bin/python -m ruff check --quiet .
.venv/bin/python -m mypy
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
exec .venv/bin/python -m pytest -q --durations=20 "$@"
