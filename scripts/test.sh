#!/usr/bin/env bash
# Sets up (or reuses) .venv with the test extras, lints the tree with ruff and type-checks the packages with
# mypy (both configured in pyproject.toml; mypy's incremental cache in .mypy_cache keeps a re-run to a second
# or two), then runs the whole test suite and lists its 20 slowest tests. A lint or type error fails the
# script before any test runs. Arguments go to pytest: `bash scripts/test.sh -m "not slow"` is the fast lane.
#
# The suite runs on two pytest-xdist workers, each handed whole test modules (--dist loadscope: a module's
# fixtures are made once) and each torch on one thread. Most of the suite's time is single-threaded Python and
# process start-up (run in one process it kept ~1.1 of 2 cores busy), so two workers fill both cores; a later
# `-n N` or `-n 0` (one process) overrides it.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh test
.venv/bin/python -m ruff check --quiet .
.venv/bin/python -m mypy
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
exec .venv/bin/python -m pytest -q -n 2 --dist loadscope --durations=20 "$@"
