#!/usr/bin/env bash
# Creates (or reuses) the project's virtual environment in .venv and installs the project into it.
# torch is pinned here, not in pyproject.toml: 2.13.0 installs a CPU build quickly on machines without a GPU,
# while pyproject keeps an open range for users who bring their own CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${WAM_VENV:-.venv}
TORCH_SPEC=${WAM_TORCH_SPEC:-torch==2.13.0}
EXTRAS=${1:-}
stamp="$VENV/.wam-installed${EXTRAS:+-$EXTRAS}"
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  "$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null 2>&1 || true
  "$VENV/bin/python" -m pip install -q "$TORCH_SPEC"
  "$VENV/bin/python" -m pip install -q -e ".${EXTRAS:+[$EXTRAS]}"
  touch "$stamp"
fi
