"""The metric cache: per sample, what a driving score needs besides the plan (NAVSIM's metric cache, in our
own format). ``wam-cache metric-cache`` writes it from the logs (``pipeline.metric_cache``);
``wam-train eval --metric-cache`` scores plans against it (``latentwam.driving_score``).

A metric cache is a folder holding ``metric_cache.npz`` (numpy arrays, read with ``allow_pickle=False``: no
object arrays, nothing runs on load) and ``manifest.json`` (written last: its presence means the arrays are
whole; it records the format version, the arrays' SHA-256, what the cache was made from and the code
version). Everything is in the sample's current ego (rear-axle) frame, x forward, y left, metres and radians,
at the trajectory's steps: step 0 is the current frame, step k the frame k x 0.5 s ahead (k = 1..8).

Per sample (N samples; ragged per-sample lists as flat arrays with ``*_offsets`` (N + 1,), sample i owning
rows ``offsets[i]:offsets[i + 1]``):

* ``token`` (N,) str, ``log_name`` (N,) str; ``ego_velocity`` / ``ego_acceleration`` (N, 2) of the current
  frame (its own ego frame); ``human_trajectory`` (N, 8, 3) the logged future poses (x, y, heading),
  ``human_valid`` (N,) bool (all 8 future frames exist in the log);
* boxes, from the log's annotations at steps 0..8 (non-reactive: the objects move as logged): ``box_offsets``,
  ``box_step`` (K,) int8, ``box_pose`` (K, 3) centre (x, y) and yaw, ``box_size`` (K, 2) length and width,
  ``box_class`` (K,) int8 into ``box_classes`` (manifest), ``box_track`` (K,) int32 (one number per object of
  the sample, the same at every step it is seen);
* with a world record (``has_map`` (N,) bool): the road, ``road_offsets``, ``road_centerline`` (R, 2) (the
  centre line from 20 m behind to 120 m ahead), ``road_half_width`` (N,); the stop lines, ``stop_offsets``,
  ``stop_line`` (L, 4) (ax, ay, bx, by), ``stop_red`` (L, 9) bool (its traffic light is red at step k);
  ``scene_label`` (N,) str (the world's label of what shapes the next 4 s; "" without a world record).
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cache._io import atomic_write_bytes
from cache.errors import CacheNotFoundError, CacheValueError, CacheVersionError
from cache.records import json_bytes
from cache.sample import NUM_TRAJECTORY_POSES

METRIC_CACHE_FORMAT = 1
ARRAYS_FILE = "metric_cache.npz"
MANIFEST_FILE = "manifest.json"
NUM_STEPS = NUM_TRAJECTORY_POSES + 1  # the current frame and the 8 future ones

_RAGGED = {"box": ("box_step", "box_pose", "box_size", "box_class", "box_track"),
           "road": ("road_centerline",), "stop": ("stop_line", "stop_red")}
_PER_SAMPLE = ("token", "log_name", "ego_velocity", "ego_acceleration", "human_trajectory", "human_valid",
               "has_map", "road_half_width", "scene_label")
ARRAY_NAMES: tuple[str, ...] = (*_PER_SAMPLE, *(f"{k}_offsets" for k in _RAGGED), *(a for v in _RAGGED.values()
                                                                                   for a in v))


@dataclass(frozen=True)
class MetricCache:
    """A metric cache in memory: ``arrays`` by the names in the module docstring, ``manifest`` as written."""

    arrays: dict[str, np.ndarray]
    manifest: dict[str, Any]

    @property
    def num_samples(self) -> int:
        return len(self.arrays["token"])

    @property
    def box_classes(self) -> tuple[str, ...]:
        return tuple(self.manifest["box_classes"])

    @property
    def labels(self) -> tuple[str, ...]:
        """The world's scene labels, in its own order (empty without world records)."""
        return tuple(self.manifest.get("labels", ()))

    def rows(self, kind: str, i: int) -> slice:
        """The rows of sample ``i`` in the flat arrays of ``kind`` (box, road or stop)."""
        off = self.arrays[f"{kind}_offsets"]
        return slice(int(off[i]), int(off[i + 1]))

    def positions(self, tokens) -> np.ndarray:
        """(len(tokens),) int64 row of each token in this cache, -1 where it has none."""
        at = {str(t): i for i, t in enumerate(self.arrays["token"])}
        return np.array([at.get(str(t), -1) for t in tokens], np.int64)


def check_arrays(arrays: dict[str, np.ndarray]) -> None:
    """CacheValueError naming the array for a missing one, an object array or inconsistent lengths."""
    missing = [name for name in ARRAY_NAMES if name not in arrays]
    if missing:
        raise CacheValueError(f"metric cache arrays missing: {missing}")
    for name, arr in arrays.items():
        if arr.dtype == object:
            raise CacheValueError(f"metric cache array {name!r} is an object array (not storable without pickle)")
    n = len(arrays["token"])
    for name in _PER_SAMPLE:
        if len(arrays[name]) != n:
            raise CacheValueError(f"metric cache array {name!r} has {len(arrays[name])} rows", expected=n,
                                  actual=len(arrays[name]))
    for kind, names in _RAGGED.items():
        off = arrays[f"{kind}_offsets"]
        if len(off) != n + 1 or off[0] != 0 or np.any(np.diff(off) < 0):
            raise CacheValueError(f"metric cache array {kind}_offsets is not an (N + 1,) non-decreasing offset "
                                  "array from 0")
        for name in names:
            if len(arrays[name]) != off[-1]:
                raise CacheValueError(f"metric cache array {name!r} has {len(arrays[name])} rows",
                                      expected=int(off[-1]), actual=len(arrays[name]))
    if arrays["human_trajectory"].shape[1:] != (NUM_TRAJECTORY_POSES, 3):
        raise CacheValueError("metric cache array 'human_trajectory' has the wrong shape",
                              expected=(n, NUM_TRAJECTORY_POSES, 3), actual=arrays["human_trajectory"].shape)
    if arrays["stop_red"].shape[1:] != (NUM_STEPS,):
        raise CacheValueError("metric cache array 'stop_red' has the wrong shape",
                              expected=(len(arrays["stop_red"]), NUM_STEPS), actual=arrays["stop_red"].shape)


def write_metric_cache(out: str | Path, arrays: dict[str, np.ndarray], record: dict[str, Any]) -> dict[str, Any]:
    """Write ``arrays`` and a manifest with ``record`` (what it was made from: JSON-ready) to the folder ``out``,
    the arrays first, the manifest last (each through a temp file + rename); returns the manifest."""
    check_arrays(arrays)
    out = Path(out)
    buf = io.BytesIO()
    named: dict[str, Any] = {name: arrays[name] for name in ARRAY_NAMES}
    np.savez_compressed(buf, **named)
    data = buf.getvalue()
    atomic_write_bytes(out / ARRAYS_FILE, data)
    manifest = {"format": "latent-wam metric cache", "format_version": METRIC_CACHE_FORMAT,
                "num_samples": len(arrays["token"]), "arrays_sha256": hashlib.sha256(data).hexdigest(), **record}
    atomic_write_bytes(out / MANIFEST_FILE, json_bytes(manifest))
    return manifest


def read_metric_cache(path: str | Path) -> MetricCache:
    """The metric cache in folder ``path``. CacheNotFoundError without a manifest (not a metric cache, or one
    whose writing did not finish), CacheVersionError for another format version, CacheValueError for arrays
    that are not the ones the manifest names (their SHA-256) or do not fit together."""
    path = Path(path)
    try:
        manifest = json.loads((path / MANIFEST_FILE).read_bytes())
    except FileNotFoundError as exc:
        raise CacheNotFoundError(f"no {MANIFEST_FILE}: not a metric cache (make one with `wam-cache metric-cache`)",
                                 path=path) from exc
    except (OSError, ValueError) as exc:
        raise CacheValueError(f"cannot read {MANIFEST_FILE} ({exc})", path=path) from exc
    if not isinstance(manifest, dict) or manifest.get("format_version") != METRIC_CACHE_FORMAT:
        version = manifest.get("format_version") if isinstance(manifest, dict) else None
        raise CacheVersionError("metric cache format version not supported; rebuild it with `wam-cache metric-cache`",
                                path=path, expected=METRIC_CACHE_FORMAT, actual=version)
    try:
        data = (path / ARRAYS_FILE).read_bytes()
    except OSError as exc:
        raise CacheValueError(f"cannot read {ARRAYS_FILE} ({exc})", path=path) from exc
    if hashlib.sha256(data).hexdigest() != manifest.get("arrays_sha256"):
        raise CacheValueError(f"{ARRAYS_FILE} is not the file its manifest names (SHA-256 differs): damaged or "
                              "replaced; rebuild the metric cache", path=path)
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
    except ValueError as exc:
        raise CacheValueError(f"{ARRAYS_FILE} holds an array that needs pickle ({exc})", path=path) from exc
    check_arrays(arrays)
    return MetricCache(arrays, manifest)
