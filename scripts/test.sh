#!/usr/bin/env bash
# Sets up (or reuses) .venv with the test extras, type-checks the packages with mypy (config and the
# package list in pyproject.toml; its incremental cache in .mypy_cache keeps a re-run to a second or two),
# then runs the whole test suite. A type error fails the script before any test runs.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh test
.venv/bin/python -m mypy
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
exec .venv/bin/python -m pytest -q "$@"
