"""Atomic file writes for the non-Zarr files of a store (markers, tables, reports, manifest)."""

from __future__ import annotations

import os
import re
import uuid
from pathlib import Path
from typing import Any

from cache.checksum import crc32c, crc32c_hex
from wamcore.faults import fault_point
from wamcore.processes import owner_tag

_TEMP_RE = re.compile(r"^\..+\.(?P<pid>[0-9]+)@(?P<host>.+)\.[0-9a-f]{32}\.tmp$")


def temp_name(name: str) -> str:
    """The temp file an atomic write of ``name`` goes through: ``.<name>.<pid>@<host>.<uuid>.tmp``, so a
    cleanup can tell a live writer's file from one a killed process left (``temp_writer``)."""
    return f".{name}.{owner_tag()}.{uuid.uuid4().hex}.tmp"


def temp_writer(filename: str) -> tuple[int, str] | None:
    """(pid, host) of the process writing temp file ``filename``; None when the name records none (a file
    of an earlier version, or not one of ours)."""
    m = _TEMP_RE.match(filename)
    return (int(m["pid"]), m["host"]) if m else None


def atomic_write_bytes(path: str | Path, data: bytes | memoryview | list[Any]) -> None:
    """Write ``data`` (bytes, or a list of buffers written back to back with no joining copy) to a temp
    file next to ``path``, fsync it and rename it over ``path``: readers (and a process killed half-way)
    see either the old file or the whole new one, never a torn one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(temp_name(path.name))
    try:
        with open(tmp, "wb", buffering=0) as f:
            fault_point(f"before_write:{path}")  # an empty temp file
            buffers = [data] if isinstance(data, (bytes, bytearray, memoryview)) else data
            _write_all(f.fileno(), [memoryview(b).cast("B") for b in buffers])
            os.fsync(f.fileno())
        fault_point(f"before_rename:{path}")  # a whole temp file, the target not yet there
        os.replace(tmp, path)
        fault_point(f"after_rename:{path}")
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


IOV_MAX = 1024
"""Buffers per readv/writev call (Linux and macOS IOV_MAX)."""


def _write_all(fd: int, bufs: list[memoryview], iov_max: int = IOV_MAX) -> None:
    """os.writev until every byte is written (writev may write less than asked, e.g. past 2 GiB)."""
    i = 0
    while i < len(bufs):
        n = os.writev(fd, bufs[i : i + iov_max])
        if n == 0 and any(b.nbytes for b in bufs[i : i + iov_max]):
            raise OSError(f"writev wrote nothing on fd {fd}")
        while i < len(bufs) and n >= bufs[i].nbytes:
            n -= bufs[i].nbytes
            i += 1
        if n:
            bufs[i] = bufs[i][n:]




def crc32c_file(path: str | Path, block: int = 1 << 24) -> str:
    """CRC-32C of a file as 8 hex digits. The shard checksum: it detects corruption (as zarr's own shard
    index checksum does) and runs at ~10 GB/s (hardware instruction, cache.checksum); sha256 would cost
    ~5x more of the write stage."""
    crc = 0
    with open(path, "rb") as f:
        while chunk := f.read(block):
            crc = crc32c(chunk, crc)
    return crc32c_hex(crc)
