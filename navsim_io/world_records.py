"""A log's world record: the map facts and scene labels a synthetic world knows and a NAVSIM log does not carry.

NAVSIM scores drivable area, traffic-light compliance and progress against the nuPlan map (road polygons, lane
connectors and their stop lines, centre lines), which is not part of the logs. The embedded demo world
(``wam-cache demo-data``) has no nuPlan map; it writes, per log, the same facts of its own road in this file:

``<data_root>/world_records/<data_split>/<log_name>.json`` (JSON, global coordinates in metres, as the logs'
``ego2global_translation``)::

    {"format_version": 1, "log_name": ..., "road": {"centerline": [[x, y], ...], "half_width_m": w},
     "stop_lines": [{"lane_connector_id": id, "a": [x, y], "b": [x, y]}, ...],
     "scene_labels": {"<frame token>": "<label>", ...}, "labels": [<label names>]}

* ``road``: the drivable area is every point within ``half_width_m`` of the centre line (a polyline), which is
  also the line progress is measured along;
* ``stop_lines``: the stop line of each traffic light of the logs' ``traffic_lights`` (same id): crossing it
  while that light is red violates traffic-light compliance;
* ``scene_labels``: what shapes each frame's next 4 s, in the world's own words (one of ``labels``).

A data root without ``world_records/`` (a real NAVSIM download) simply has no world record: the parts of the
metric cache that need one are then unavailable (``pipeline.metric_cache``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import NavsimInputError

WORLD_RECORD_FORMAT = 1
WORLD_RECORDS_DIRNAME = "world_records"


class WorldRecordError(NavsimInputError):
    """A world record that cannot be read or does not hold what this module documents."""


@dataclass(frozen=True)
class StopLine:
    lane_connector_id: int
    a: np.ndarray  # (2,) global
    b: np.ndarray  # (2,) global


@dataclass(frozen=True)
class WorldRecord:
    log_name: str
    centerline: np.ndarray  # (R, 2) float64 global
    half_width_m: float
    stop_lines: tuple[StopLine, ...]
    scene_labels: dict[str, str]  # frame token -> label
    labels: tuple[str, ...]


def world_record_path(data_root: str | Path, data_split: str, log_name: str) -> Path:
    return Path(data_root) / WORLD_RECORDS_DIRNAME / data_split / f"{log_name}.json"


def write_world_record(path: str | Path, record: WorldRecord) -> None:
    """Write ``record`` to ``path`` atomically (temp file + rename)."""
    path = Path(path)
    body = {
        "format_version": WORLD_RECORD_FORMAT, "log_name": record.log_name,
        "road": {"centerline": np.round(record.centerline, 4).tolist(), "half_width_m": record.half_width_m},
        "stop_lines": [{"lane_connector_id": s.lane_connector_id, "a": [float(v) for v in s.a],
                        "b": [float(v) for v in s.b]} for s in record.stop_lines],
        "scene_labels": dict(record.scene_labels), "labels": list(record.labels),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(body))
    os.replace(tmp, path)


def read_world_record(path: str | Path) -> WorldRecord:
    """The world record at ``path``; WorldRecordError naming the file and the field for anything malformed."""
    path = Path(path)
    try:
        body = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise WorldRecordError(f"cannot read the world record ({exc})", path=path) from exc
    if not isinstance(body, dict) or body.get("format_version") != WORLD_RECORD_FORMAT:
        version = body.get("format_version") if isinstance(body, dict) else None
        raise WorldRecordError(f"format_version {version!r}, expected {WORLD_RECORD_FORMAT}", path=path)
    try:
        centerline = np.asarray(body["road"]["centerline"], dtype=np.float64)
        half_width = float(body["road"]["half_width_m"])
        stops = tuple(StopLine(int(s["lane_connector_id"]), _point(s["a"]), _point(s["b"])) for s in body["stop_lines"])
        labels = tuple(str(x) for x in body["labels"])
        scene_labels = {str(k): str(v) for k, v in _mapping(body["scene_labels"]).items()}
        log_name = str(body["log_name"])
    except (KeyError, TypeError, ValueError) as exc:
        raise WorldRecordError(f"malformed world record ({type(exc).__name__}: {exc})", path=path) from exc
    if centerline.ndim != 2 or centerline.shape[1] != 2 or len(centerline) < 2 or not np.isfinite(centerline).all():
        raise WorldRecordError(f"road.centerline must be >= 2 finite (x, y) points, got shape {centerline.shape}",
                               path=path)
    if not half_width > 0:
        raise WorldRecordError(f"road.half_width_m must be > 0, got {half_width}", path=path)
    unknown = sorted(set(scene_labels.values()) - set(labels))
    if unknown:
        raise WorldRecordError(f"scene_labels uses {unknown}, not among labels {list(labels)}", path=path)
    return WorldRecord(log_name, centerline, half_width, stops, scene_labels, labels)


def _point(value: Any) -> np.ndarray:
    p = np.asarray(value, dtype=np.float64)
    if p.shape != (2,) or not np.isfinite(p).all():
        raise ValueError(f"expected a finite (x, y) point, got {value!r}")
    return p


def _mapping(value: Any) -> dict:
    if not isinstance(value, dict):
        raise TypeError(f"expected an object, got {type(value).__name__}")
    return value
