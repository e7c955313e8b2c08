"""The code version recorded in every cache and checkpoint (provenance)."""

from __future__ import annotations

import importlib.metadata
import subprocess
from pathlib import Path
from typing import Any

_REPO = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str | None:
    if not (_REPO / ".git").exists():
        return None
    try:
        out = subprocess.run(["git", "-C", str(_REPO), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def code_version() -> dict[str, Any]:
    """Package version and, when run from a git checkout, the commit, ``git describe`` and dirtiness."""
    try:
        package = importlib.metadata.version("latent-wam")
    except importlib.metadata.PackageNotFoundError:
        package = None
    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {
        "package": package,
        "git_commit": commit,
        "git_describe": _git("describe", "--always", "--dirty", "--tags") if commit else None,
        "git_dirty": bool(status) if status is not None else None,
    }


def code_version_string(info: dict[str, Any] | None = None) -> str:
    """``git:<describe>`` of the checkout, else ``latent-wam <version>``, else ``unknown``."""
    info = info if info is not None else code_version()
    if info.get("git_describe"):
        return f"git:{info['git_describe']}"
    if info.get("package"):
        return f"latent-wam {info['package']}"
    return "unknown"
