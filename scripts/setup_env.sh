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
  echo "setting up $VENV (${TORCH_SPEC}, project${EXTRAS:+ with [$EXTRAS]}); log in $VENV/install.log" >&2
  log="$VENV/install.log"
  # pip's output goes to the log; it is shown only if the install fails.
  if ! { "$VENV/bin/python" -m pip install -q "$TORCH_SPEC" &&
         "$VENV/bin/python" -m pip install -q -e ".${EXTRAS:+[$EXTRAS]}"; } >"$log" 2>&1; then
    cat "$log" >&2
    echo "set-up failed (see above)" >&2
    exit 1
  fi
  touch "$stamp"
fi
