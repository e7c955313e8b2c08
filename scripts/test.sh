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
#
# Python caches each module's bytecode (__pycache__) on first import, unless PYTHONDONTWRITEBYTECODE is set, as
# many container images set it. The suite starts a few hundred Python processes that import torch; without the
# cache each compiles torch's modules from source again (on a fresh clone on 2 cores the suite took 7:54 with
# the variable set, against 6:24 with the cache; docs/benchmarks.md "The test suite"), so this script lets
# Python write it.
set -euo pipefail
cd "$(dirname "$0")/.."
unset PYTHONDONTWRITEBYTECODE
bash scripts/setup_env.sh test
.venv/bin/python -m ruff check --quiet .
.venv/bin/python -m mypy
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
exec .venv/bin/python -m pytest -q -n 2 --dist loadscope --durations=20 "$@"
