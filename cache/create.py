"""Creating a store from a plan; safe for many independent processes (a Slurm array, Ray tasks) at once, on a
local file system or on object storage (``cache.location``).

``create_store`` builds the complete metadata and plan-owned arrays in a private temp directory and moves it
into place: a rename on a local file system (exactly one creator wins), an upload with the root ``zarr.json``
last on object storage (a conditional-PUT claim keeps creators with different plans apart). Every other
process finds the store and checks that it was created from the same plan (``plan_sha256``). The bytes are a
pure function of the plan, so it does not matter which process creates it.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import shutil
import socket
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from cache import schema
from cache.errors import CacheError, CachePlanMismatchError, CacheWriteError
from cache.index import FrameTable, write_frames_table, write_samples_table
from cache.location import CacheLocation, as_location
from cache.plan import PENDING, CachePlan, check_plan
from cache.records import json_bytes
from cache.shard_format import create_array


def _check_writable(path: Path) -> None:
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CacheWriteError(f"cannot create the output's parent directory ({exc.strerror})", path=parent) from None
    if not parent.is_dir():
        raise CacheWriteError("output's parent is not a directory", path=parent)
    if path.exists() and not path.is_dir():
        raise CacheWriteError("output exists and is not a directory", path=path)
    # Probe by writing: os.access says yes to root and knows nothing of read-only mounts or full disks.
    for folder in (parent, path) if path.is_dir() else (parent,):
        probe = folder / f".wam-cache-write-probe-{uuid.uuid4().hex[:12]}"
        try:
            probe.write_bytes(b"")
        except OSError as exc:
            raise CacheWriteError(f"output location is not writable ({exc.strerror})", path=folder) from None
        probe.unlink(missing_ok=True)


def _foreign_files(loc: CacheLocation) -> list[str]:
    """Files at a remote output that are not a creation in progress (a store without its root zarr.json)."""
    return [k for k in loc.list_files() if k != schema.CREATE_CLAIM]


def check_output_writable(path: str | Path | CacheLocation) -> None:
    """Fail at once (before any planning) if a cache cannot be written at ``path`` (a directory or a URL)."""
    loc = as_location(path)
    if not loc.is_local:
        loc.check_writable()
        if not loc.isfile("zarr.json") and not loc.isfile(schema.CREATE_CLAIM) and _foreign_files(loc):
            raise CacheWriteError("output prefix holds objects and is not a cache; choose another --out",
                                  path=loc.display())
        return
    path = loc.path
    _check_writable(path)
    if path.is_dir() and not (path / "zarr.json").exists() and any(path.iterdir()):
        raise CacheWriteError("output directory exists, is not empty and is not a cache; choose another --out",
                              path=path)


def _write_new_store(tmp: Path, plan: CachePlan) -> None:
    L = plan.layout
    group = zarr.open_group(str(tmp), mode="w-", zarr_format=3, attributes=plan.attributes())
    specs = schema.array_specs(L)
    arrays = {name: create_array(group, spec) for name, spec in specs.items()}
    data: dict[str, np.ndarray] = {
        schema.INTRINSICS: np.asarray(plan.intrinsics, np.float32),
        schema.CAM2EGO: np.asarray(plan.cam2ego, np.float32),
        schema.EGO_STATUS: np.asarray(plan.ego_status, np.float32),
        schema.GLOBAL_POSE: np.asarray(plan.global_pose, np.float64),
        schema.TIMESTAMP: np.asarray(plan.timestamp, np.int64),
        schema.SAMPLE_FRAMES: np.asarray(plan.samples.frame_indices, np.int32),
        schema.SAMPLE_TRAJECTORY: np.asarray(plan.samples.trajectory, np.float32),
        schema.SAMPLE_COMMAND: np.asarray(plan.samples.command, np.int8),
    }
    for name, value in data.items():
        if value.size:
            arrays[name][...] = value
    write_samples_table(tmp, plan.samples, L.frame_offsets)
    F = L.num_frames
    write_frames_table(
        tmp,
        FrameTable(
            token=list(plan.frame_tokens),
            log=list(plan.frame_logs),
            log_index=np.asarray(plan.frame_log_index, np.int32),
            timestamp=np.asarray(plan.timestamp, np.int64),
            shard=(np.arange(F) // L.frames_per_shard).astype(np.int32),
            valid=np.zeros(F, bool),
            reason=[PENDING] * F,
        ),
    )
    (tmp / schema.DONE_DIR).mkdir()


CREATE_WAIT_S = 120.0
"""Object storage: how long a process that lost the creation claim to a creator with the same plan waits for
that creator's root zarr.json before it uploads the (identical) store itself."""


def _upload_tree(loc: CacheLocation, tmp: Path) -> None:
    """Upload a store built in ``tmp``: every file, the root zarr.json last (its presence means "store exists")."""
    files = {p.relative_to(tmp).as_posix(): p for p in sorted(tmp.rglob("*")) if p.is_file()}
    root = files.pop("zarr.json")
    try:
        loc.fs.pipe({loc.key(k): p.read_bytes() for k, p in files.items()})  # concurrent PUTs
    except OSError as exc:
        raise CacheWriteError(f"cannot upload the new store ({type(exc).__name__}: {exc})", path=loc.display()) from exc
    loc.write_bytes("zarr.json", root.read_bytes())


def _create_remote(loc: CacheLocation, plan: CachePlan) -> bool:
    if loc.isfile("zarr.json"):
        check_plan(loc, plan)
        return False
    ours = plan.fingerprint()
    claim = {"plan_sha256": ours, "host": socket.gethostname(), "pid": os.getpid(),
             "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    if not loc.create_bytes(schema.CREATE_CLAIM, json_bytes(claim)):
        # Another process is uploading a store here. Refuse a different plan before writing anything; with
        # the same plan wait for it (the bytes would be the same), and take over if it failed or never finishes.
        deadline = time.monotonic() + CREATE_WAIT_S
        while True:
            if loc.isfile("zarr.json"):
                check_plan(loc, plan)
                return False
            try:
                theirs = json.loads(loc.read_bytes(schema.CREATE_CLAIM))
            except (CacheError, ValueError):
                theirs = None  # finished meanwhile (claim removed) or unreadable: look again
            if theirs is not None and theirs.get("plan_sha256") != ours:
                raise CachePlanMismatchError(
                    f"another process ({theirs.get('host')}, pid {theirs.get('pid')}) is creating a cache from a "
                    "different plan here; use another --out", path=loc.display(),
                    expected=str(theirs.get("plan_sha256"))[:16], actual=ours[:16])
            if (theirs or {}).get("failed") or time.monotonic() > deadline or _claim_age_s(theirs) > CREATE_WAIT_S:
                break  # that creator failed or died: upload the (identical) store ourselves
            time.sleep(0.5)
    elif _foreign_files(loc):
        loc.delete(schema.CREATE_CLAIM)
        raise CacheWriteError("output prefix holds objects and is not a cache; choose another --out",
                              path=loc.display())
    try:
        with tempfile.TemporaryDirectory(prefix="wam-cache-create-") as d:
            tmp = Path(d) / "store.zarr"
            _write_new_store(tmp, plan)
            _upload_tree(loc, tmp)
    except BaseException:
        # Leave a claim saying so: the next creator with this plan takes over at once (the objects already
        # uploaded are its own bytes), one with another plan is still refused.
        try:
            loc.write_bytes(schema.CREATE_CLAIM, json_bytes({**claim, "failed": True}))
        except CacheError:
            pass
        raise
    loc.delete(schema.CREATE_CLAIM)
    check_plan(loc, plan)
    return True


def _claim_age_s(claim: dict[str, Any] | None) -> float:
    try:
        made = _dt.datetime.fromisoformat(str((claim or {})["created_utc"]))
    except (KeyError, ValueError):
        return 0.0
    return (_dt.datetime.now(_dt.timezone.utc) - made).total_seconds()


def create_store(path: str | Path | CacheLocation, plan: CachePlan) -> bool:
    """Create the store at ``path`` (a directory, a URL or a CacheLocation) from ``plan`` unless it exists.
    Returns True if this call created it. Safe to call from many processes at once; all of them end with the
    same store."""
    loc = as_location(path)
    if not loc.is_local:
        return _create_remote(loc, plan)
    path = loc.path
    _check_writable(path)
    if (path / "zarr.json").exists():
        check_plan(path, plan)
        return False
    if path.is_dir() and any(path.iterdir()):
        raise CacheWriteError("output directory exists, is not empty and is not a cache", path=path)
    tmp = path.parent / f".{path.name}.creating-{uuid.uuid4().hex[:12]}"
    try:
        _write_new_store(tmp, plan)
        try:
            # POSIX rename: atomic; replaces an empty directory, fails if another creator got there first.
            os.rename(tmp, path)
            return True
        except OSError as exc:
            if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST) or not (path / "zarr.json").exists():
                raise CacheWriteError(f"cannot move the new store into place ({exc.strerror})", path=path) from None
        check_plan(path, plan)
        return False
    except OSError as exc:
        if isinstance(exc, CacheError):
            raise
        raise CacheWriteError(f"cannot create the store ({exc})", path=path) from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
