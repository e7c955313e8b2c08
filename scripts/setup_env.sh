#!/usr/bin/env bash
# Creates (or reuses) the project's virtual environment in .venv and installs torch and the project into it.
#
#   bash scripts/setup_env.sh [--check] [EXTRAS]
#
# torch is pinned here, not in pyproject.toml: 2.13.0 installs a CPU build quickly on machines without a GPU,
# while pyproject keeps an open range for users who bring their own CUDA build. WAM_TORCH_SPEC (a pip
# requirement, e.g. `torch` for PyPI's CUDA build) and WAM_TORCH_INDEX (a wheel index such as
# https://download.pytorch.org/whl/cu126) replace the installed torch when they differ from what this script
# installed last; left unset, the venv keeps the torch it has (so scripts/test.sh and scripts/demo.sh do not
# undo a CUDA install).
#
# The stamp files record what was installed: $VENV/.wam-torch the torch request, $VENV/.wam-installed[-EXTRAS]
# the torch request and the extras the project was installed with. The install re-runs when a stamp is
# missing, differs from this request, or is older than pyproject.toml. --check only says which: it prints
# "up-to-date: ..." (exit 0) or "stale: <reason>" (exit 1) and installs nothing.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${WAM_VENV:-.venv}
DEFAULT_TORCH_SPEC="torch==2.13.0"
check=0
if [ "${1:-}" = "--check" ]; then check=1; shift; fi
EXTRAS=${1:-}
torch_stamp="$VENV/.wam-torch"
stamp="$VENV/.wam-installed${EXTRAS:+-$EXTRAS}"

# The torch request: the environment's when given, else the one recorded, else the default.
explicit=0
if [ -n "${WAM_TORCH_SPEC:-}" ] || [ -n "${WAM_TORCH_INDEX:-}" ]; then
  explicit=1
  want_torch="torch_spec=${WAM_TORCH_SPEC:-$DEFAULT_TORCH_SPEC}
torch_index=${WAM_TORCH_INDEX:-}"
elif [ -f "$torch_stamp" ]; then
  want_torch=$(cat "$torch_stamp")
else
  want_torch="torch_spec=$DEFAULT_TORCH_SPEC
torch_index="
fi
want_stamp="$want_torch
extras=$EXTRAS"
torch_spec=$(sed -n 's/^torch_spec=//p' <<<"$want_torch")
torch_index=$(sed -n 's/^torch_index=//p' <<<"$want_torch")
# "SPEC" or "SPEC from INDEX" of a torch request in the stamps' format.
describe_torch() {
  local spec index
  spec=$(sed -n 's/^torch_spec=//p' <<<"$1")
  index=$(sed -n 's/^torch_index=//p' <<<"$1")
  echo "'$spec'${index:+ from $index}"
}

# Prints why the torch install is stale (nothing when it is up to date).
torch_reason() {
  if [ ! -f "$torch_stamp" ]; then echo "torch not installed by this script yet ($torch_stamp missing)"
  elif [ "$(cat "$torch_stamp")" != "$want_torch" ]; then
    echo "torch installed as $(describe_torch "$(cat "$torch_stamp")"), asked for $(describe_torch "$want_torch")"
  fi
}
# Prints why the project install is stale (nothing when it is up to date).
project_reason() {
  if [ ! -f "$stamp" ]; then echo "project${EXTRAS:+ [$EXTRAS]} not installed yet ($stamp missing)"
  elif [ pyproject.toml -nt "$stamp" ]; then echo "pyproject.toml is newer than $stamp"
  elif [ "$(cat "$stamp")" != "$want_stamp" ]; then echo "$stamp records another install than this one"
  fi
}

reason=""
[ -x "$VENV/bin/python" ] || reason="no virtual environment at $VENV"
[ -n "$reason" ] || reason=$(torch_reason)
[ -n "$reason" ] || reason=$(project_reason)
if [ "$check" = 1 ]; then
  if [ -n "$reason" ]; then echo "stale: $reason"; exit 1; fi
  echo "up-to-date: $VENV ($torch_spec${torch_index:+ from $torch_index}, project${EXTRAS:+ with [$EXTRAS]})"
  exit 0
fi
[ -n "$reason" ] || exit 0

if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
echo "setting up $VENV ($torch_spec${torch_index:+ from $torch_index}, project${EXTRAS:+ with [$EXTRAS]}): $reason;" \
     "log in $VENV/install.log" >&2
log="$VENV/install.log"
# --no-compile: pip would byte-compile every installed module (torch, ray and transformers are thousands of
# files, ~40 s of a 2-minute install on a 2-core machine); Python compiles the few it imports on first use.
pip=("$VENV/bin/python" -m pip)
pip_install=("${pip[@]}" install -q --no-compile)
install_torch() {
  # pip counts any installed torch as satisfying a plain `torch` (2.13.0+cpu included), so an explicitly
  # requested torch replaces the one there rather than being skipped.
  # (Each step says `|| return 1`: inside the `if !` below, bash does not stop a function at a failed command.)
  if [ "$explicit" = 1 ] && "${pip[@]}" show -q torch >/dev/null 2>&1; then
    rm -f "$torch_stamp" || return 1
    "${pip[@]}" uninstall -y -q torch || return 1
  fi
  "${pip_install[@]}" "$torch_spec" ${torch_index:+--index-url "$torch_index"} || return 1
  printf '%s\n' "$want_torch" >"$torch_stamp"
}
# pip's output goes to the log; it is shown only if the install fails.
if ! { { [ -z "$(torch_reason)" ] || install_torch; } &&
       "${pip_install[@]}" -e ".${EXTRAS:+[$EXTRAS]}"; } >"$log" 2>&1; then
  cat "$log" >&2
  echo "set-up failed (see above)" >&2
  exit 1
fi
printf '%s\n' "$want_stamp" >"$stamp"
