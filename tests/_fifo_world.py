"""A copy of the synthetic world whose later images are FIFOs: a build that reaches one waits there."""

from __future__ import annotations

import os
import shutil
from pathlib import Path


def blocking_copy(ds, dst: Path, from_log_index: int) -> list[Path]:
    """A copy of the synthetic world (files symlinked) in which every image of a frame at ``from_log_index``
    or later in its log is a FIFO: reading one waits for a writer, so a build (and its decode workers) stops
    there, for certain, after writing the shards before it. Returns the FIFOs."""
    shutil.copytree(ds.root, dst, copy_function=os.symlink)
    fifos = []
    for log in ds.logs.values():
        for paths in log.data_paths.values():
            for data_path in paths[from_log_index:]:
                p = dst / "sensor_blobs" / ds.data_split / data_path
                p.unlink()
                os.mkfifo(p)
                fifos.append(p)
    return fifos
