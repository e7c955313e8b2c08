"""Default output locations: under ``$NAVSIM_EXP_ROOT`` when it is set (NAVSIM's own root for experiment
outputs), else relative to the working directory.

* caches: ``<root>/caches/<split>_<teacher>.zarr`` (``wam-cache build`` without ``--out``)
* runs:   ``<root>/runs/<config name>``             (``wam-train run`` without ``--out``)

An explicit ``--out`` always wins; these functions only supply the value when none was given.
"""

from __future__ import annotations

import os
from pathlib import Path

EXP_ROOT_ENV = "NAVSIM_EXP_ROOT"


def experiment_root() -> Path:
    """``$NAVSIM_EXP_ROOT`` (``~`` expanded) when set and non-empty, else the relative path ``.``."""
    env = os.environ.get(EXP_ROOT_ENV, "")
    return Path(env).expanduser() if env else Path()


def default_cache_path(teacher: str, *, split: str | None = None,
                       split_file: str | os.PathLike[str] | None = None) -> str:
    """Where ``wam-cache build`` writes without ``--out``: named after ``--split`` or the stem of
    ``--split-file`` (``split`` when neither is given) and the teacher."""
    name = split or Path(split_file or "split").stem
    return str(experiment_root() / "caches" / f"{name}_{teacher}.zarr")


def default_run_dir(name: str) -> str:
    """Where ``wam-train run`` writes without ``--out``: named after the experiment config's ``name``."""
    return str(experiment_root() / "runs" / name)
