"""The Parquet side tables of a cache: ``index/frames.parquet`` and ``index/samples.parquet``.

They hold what does not belong in numeric arrays (tokens, log names, per-frame status) and repeat the
sample references so the cache can be queried with pandas/pyarrow alone. The Zarr arrays stay the source
of truth for the reader; ``cache.verify`` checks that both agree.

frames.parquet:  frame (int64), token, log, log_index (int32, frame's index in its log pickle),
                 timestamp (int64 µs), shard (int32), valid (bool), reason (see schema.REASON_*), detail
samples.parquet: sample (int64), token (current frame's token), log, current_frame (int64),
                 frame_indices (list<int32>[T], -1 missing), command (int8),
                 trajectory (list<list<float32>[3]>[8])
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from cache import schema
from cache.errors import CacheNotFoundError, CacheStorageError
from cache.location import CacheLocation, as_location
from cache.sample import NUM_TRAJECTORY_POSES


@dataclass
class FrameTable:
    token: list[str]
    log: list[str]
    log_index: np.ndarray  # (F,) int32
    timestamp: np.ndarray  # (F,) int64
    shard: np.ndarray  # (F,) int32
    valid: np.ndarray  # (F,) bool
    reason: list[str]
    detail: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = len(self.token)
        if not self.detail:
            self.detail = [""] * n
        for name in ("log", "log_index", "timestamp", "shard", "valid", "reason", "detail"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"frame table column {name!r} has {len(getattr(self, name))} rows, token has {n}")

    def __len__(self) -> int:
        return len(self.token)


@dataclass
class SampleTable:
    token: list[str]
    log: list[str]
    current_frame: np.ndarray  # (N,) int64
    frame_indices: np.ndarray  # (N, T) int32
    command: np.ndarray  # (N,) int8
    trajectory: np.ndarray  # (N, 8, 3) float32

    def __len__(self) -> int:
        return len(self.token)


def _write_table(store: str | Path | CacheLocation, key: str, table: pa.Table) -> None:
    buf = io.BytesIO()
    # No statistics/page index variation: the same rows give the same bytes from any process.
    pq.write_table(table, buf, compression="zstd", write_statistics=False)
    as_location(store).write_bytes(key, buf.getvalue())


def _read_table(store: str | Path | CacheLocation, key: str) -> pa.Table:
    loc = as_location(store)
    try:
        data = loc.read_bytes(key)
    except CacheNotFoundError:
        raise CacheNotFoundError("index table not found", path=loc.display(key)) from None
    # The reader reads through an Arrow-owned copy, not the bytes object: Arrow's I/O threads may drop the
    # last reference after read_table returns, and releasing a Python-owned buffer needs the GIL; at
    # interpreter exit (a command that fails right after reading the index) that thread is killed inside a
    # C++ destructor and the process aborts ("terminate called without an active exception").
    owned = pa.allocate_buffer(len(data))
    memoryview(owned).cast("B")[:] = data
    try:
        return pq.read_table(pa.BufferReader(owned))
    except (pa.ArrowInvalid, OSError) as exc:
        raise CacheStorageError(f"cannot read Parquet table ({exc})", path=loc.display(key)) from None


def write_frames_table(store: str | Path | CacheLocation, frames: FrameTable) -> None:
    n = len(frames)
    table = pa.table(
        {
            "frame": pa.array(np.arange(n, dtype=np.int64)),
            "token": pa.array(frames.token, pa.string()),
            "log": pa.array(frames.log, pa.string()),
            "log_index": pa.array(np.asarray(frames.log_index, np.int32)),
            "timestamp": pa.array(np.asarray(frames.timestamp, np.int64)),
            "shard": pa.array(np.asarray(frames.shard, np.int32)),
            "valid": pa.array(np.asarray(frames.valid, bool)),
            "reason": pa.array(frames.reason, pa.string()),
            "detail": pa.array(frames.detail, pa.string()),
        },
        metadata={b"schema_version": str(schema.SCHEMA_VERSION).encode()},
    )
    _write_table(store, schema.FRAMES_TABLE, table)


def read_frames_table(store: str | Path | CacheLocation) -> FrameTable:
    t = _read_table(store, schema.FRAMES_TABLE)
    return FrameTable(
        token=t.column("token").to_pylist(),
        log=t.column("log").to_pylist(),
        log_index=t.column("log_index").to_numpy().astype(np.int32),
        timestamp=t.column("timestamp").to_numpy().astype(np.int64),
        shard=t.column("shard").to_numpy().astype(np.int32),
        valid=t.column("valid").to_numpy(zero_copy_only=False).astype(bool),
        reason=t.column("reason").to_pylist(),
        detail=t.column("detail").to_pylist(),
    )


def write_samples_table(store: str | Path | CacheLocation, samples: SampleTable,
                        frame_offsets: tuple[int, ...]) -> None:
    n = len(samples)
    T = len(frame_offsets)
    fi = np.asarray(samples.frame_indices, np.int32).reshape(n, T)
    traj = np.asarray(samples.trajectory, np.float32).reshape(n, NUM_TRAJECTORY_POSES, 3)
    poses = pa.FixedSizeListArray.from_arrays(pa.array(traj.reshape(-1)), 3)
    table = pa.table(
        {
            "sample": pa.array(np.arange(n, dtype=np.int64)),
            "token": pa.array(samples.token, pa.string()),
            "log": pa.array(samples.log, pa.string()),
            "current_frame": pa.array(np.asarray(samples.current_frame, np.int64)),
            "frame_indices": pa.FixedSizeListArray.from_arrays(pa.array(fi.reshape(-1)), T),
            "command": pa.array(np.asarray(samples.command, np.int8)),
            "trajectory": pa.FixedSizeListArray.from_arrays(poses, NUM_TRAJECTORY_POSES),
        },
        metadata={
            b"schema_version": str(schema.SCHEMA_VERSION).encode(),
            b"frame_offsets": json.dumps(list(frame_offsets)).encode(),
        },
    )
    _write_table(store, schema.SAMPLES_TABLE, table)


def read_samples_table(store: str | Path | CacheLocation) -> SampleTable:
    t = _read_table(store, schema.SAMPLES_TABLE)
    n = t.num_rows
    fi_col = t.column("frame_indices").combine_chunks()
    T = fi_col.type.list_size
    traj_flat = pc.list_flatten(pc.list_flatten(t.column("trajectory"))).to_numpy()
    return SampleTable(
        token=t.column("token").to_pylist(),
        log=t.column("log").to_pylist(),
        current_frame=t.column("current_frame").to_numpy().astype(np.int64),
        frame_indices=pc.list_flatten(fi_col).to_numpy().astype(np.int32).reshape(n, T),
        command=t.column("command").to_numpy().astype(np.int8),
        trajectory=traj_flat.astype(np.float32).reshape(n, NUM_TRAJECTORY_POSES, 3),
    )
