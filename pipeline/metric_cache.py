"""``wam-cache metric-cache``: the metric cache of a split (``cache.metric_cache`` says what it holds), read
from the logs and, where the data root has them, the logs' world records (``navsim_io.world_records``).

The samples are the split's NAVSIM scenes (``pipeline.splits``), keyed by token as the feature cache keys
them, so a plan from any cache of the same split finds its entry. From each log: the current frame's pose,
velocity and acceleration, the logged future poses (the human trajectory, exactly as the cache's target is
computed), the annotated boxes and traffic-light states at steps 0..8, each box moved from its frame's ego
frame into the current one. From the world record, where there is one: the road centre line and half width
near the ego, the stop lines with their lights' states per step, and the scene labels. Without one those
arrays are empty and ``has_map`` is False: the scorer then reports the map's sub-scores as unavailable.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cache.metric_cache import NUM_STEPS, write_metric_cache
from navsim_io.annotations import BOX_CLASSES, FrameBoxes, frame_boxes, frame_traffic_lights
from navsim_io.logs import FrameRecord, load_log, parse_frame, resolve_data_root
from navsim_io.world_records import WorldRecord, read_world_record, world_record_path
from wamcore.progress import Progress
from wamcore.rigid import absolute_to_relative_se2, relative_to_absolute_se2
from wamcore.version import code_version

from .errors import PipelineError
from .splits import SampleConfig, Scene, resolve_scenes

ROAD_BEHIND_M = 20.0  # centre line kept behind the ego: the rear of its box and a reversing plan
ROAD_AHEAD_M = 120.0  # ... and ahead: 4 s at 30 m/s is 120 m (the scorer's horizon)
STOP_LINE_RANGE_M = 150.0  # stop lines kept within this distance of the ego (beyond any 4-s plan)


@dataclass
class _Rows:
    """The metric cache's arrays as per-sample lists, concatenated at the end."""

    per_sample: dict[str, list] = field(default_factory=lambda: {k: [] for k in (
        "token", "log_name", "ego_velocity", "ego_acceleration", "human_trajectory", "human_valid", "has_map",
        "road_half_width", "scene_label")})
    ragged: dict[str, list] = field(default_factory=lambda: {k: [] for k in (
        "box_step", "box_pose", "box_size", "box_class", "box_track", "road_centerline", "stop_line", "stop_red")})
    counts: dict[str, list] = field(default_factory=lambda: {"box": [], "road": [], "stop": []})


def build_metric_cache(out: str | Path, *, split: str | None = None, split_file: str | Path | None = None,
                       data_split: str | None = None, data_root: str | Path | None = None,
                       devkit_root: str | Path | None = None, progress: bool = False) -> dict[str, Any]:
    """Write the metric cache of the split's scenes to the folder ``out``; returns its manifest record.
    Raises the pipeline's and navsim_io's typed errors for a bad split, data root, log or world record."""
    root = resolve_data_root(data_root)
    resolved, _filter, scenes = resolve_scenes(root, split=split, split_file=split_file, data_split=data_split,
                                               devkit_root=devkit_root, progress=progress)
    if not scenes:
        raise PipelineError("the split selects no scenes", path=root)
    by_log: dict[Path, list[Scene]] = {}
    for scene in scenes:
        by_log.setdefault(scene.log_path, []).append(scene)
    rows, labels, with_record = _Rows(), None, 0
    bar = Progress(len(by_log), "metric cache", unit="logs") if progress else None
    try:
        for log_path, log_scenes in sorted(by_log.items()):
            record = _world_record(root, resolved, log_path)
            if record is not None:
                labels, with_record = record.labels, with_record + 1
            _add_log(rows, log_path, log_scenes, record)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    manifest = {"split": split, "split_file": str(split_file) if split_file else None, "data_split": resolved,
                "data_root": str(root), "num_logs": len(by_log), "logs_with_world_record": with_record,
                "box_classes": list(BOX_CLASSES), "labels": list(labels or ()), "code_version": code_version()}
    return write_metric_cache(out, _arrays(rows), manifest)


def _world_record(root: Path, data_split: str, log_path: Path) -> WorldRecord | None:
    path = world_record_path(root, data_split, log_path.stem)
    return read_world_record(path) if path.is_file() else None


@dataclass(frozen=True)
class _LogFrame:
    """One log entry as the metric cache reads it, parsed once however many samples use it."""

    record: FrameRecord
    boxes: FrameBoxes  # in the frame's own ego frame
    box_world: np.ndarray  # (K, 3) the boxes' centres and yaws in global coordinates
    lights: dict[int, bool]  # traffic-light id -> red


def _log_frame(raw: dict, log_path: Path, index: int) -> _LogFrame:
    record = parse_frame(raw, log_path=log_path, cameras=(), index=index)
    boxes = frame_boxes(raw, path=log_path)
    world = relative_to_absolute_se2(boxes.pose, record.pose)  # (K, 3)
    return _LogFrame(record, boxes, world, frame_traffic_lights(raw, path=log_path))


def _add_log(rows: _Rows, log_path: Path, scenes: list[Scene], record: WorldRecord | None) -> None:
    """Append the rows of every scene of one log."""
    raw = load_log(log_path)
    step = SampleConfig().trajectory_step  # log frames per trajectory pose (0.5 s)
    frames: dict[int, _LogFrame] = {}
    for scene in scenes:
        idx = [i for i in (scene.current_index + k * step for k in range(NUM_STEPS)) if i < len(raw)]
        for i in (i for i in idx if i not in frames):
            frames[i] = _log_frame(raw[i], log_path, i)
        _add_sample(rows, scene, [(k, frames[i]) for k, i in enumerate(idx)], record)


def _add_sample(rows: _Rows, scene: Scene, steps: list[tuple[int, _LogFrame]], record: WorldRecord | None) -> None:
    """One sample's rows: ``steps`` holds (step, log frame) for the steps inside the log (step 0: current)."""
    current = steps[0][1].record
    origin = current.pose  # (3,) global rear axle
    human = np.full((NUM_STEPS - 1, 3), np.nan)
    future = [f.record.pose for k, f in steps if k > 0]
    if future:
        human[:len(future)] = absolute_to_relative_se2(np.stack(future), origin)
    ps = rows.per_sample
    ps["token"].append(scene.token)
    ps["log_name"].append(scene.log_name)
    ps["ego_velocity"].append(current.velocity)
    ps["ego_acceleration"].append(current.acceleration)
    ps["human_trajectory"].append(human)
    ps["human_valid"].append(len(future) == NUM_STEPS - 1)
    _add_boxes(rows, steps, origin)
    _add_map(rows, scene, steps, origin, record)


def _add_boxes(rows: _Rows, steps: list[tuple[int, _LogFrame]], origin: np.ndarray) -> None:
    """Every annotated box of the sample's steps, in the current ego frame, tracks numbered per sample."""
    tracks: dict[str, int] = {}
    count = 0
    for k, f in steps:
        b = f.boxes
        if not len(b.pose):
            continue
        rows.ragged["box_step"].append(np.full(len(b.pose), k, np.int8))
        rows.ragged["box_pose"].append(absolute_to_relative_se2(f.box_world, origin))
        rows.ragged["box_size"].append(b.size)
        rows.ragged["box_class"].append(b.class_index)
        rows.ragged["box_track"].append(np.array([tracks.setdefault(t, len(tracks)) for t in b.track], np.int32))
        count += len(b.pose)
    rows.counts["box"].append(count)


def _add_map(rows: _Rows, scene: Scene, steps: list[tuple[int, _LogFrame]], origin: np.ndarray,
             record: WorldRecord | None) -> None:
    """The road near the ego, the stop lines with their lights' states, the scene label (all empty without a
    world record)."""
    ps = rows.per_sample
    ps["has_map"].append(record is not None)
    if record is None:
        ps["road_half_width"].append(np.nan)
        ps["scene_label"].append("")
        rows.counts["road"].append(0)
        rows.counts["stop"].append(0)
        return
    line = _local_points(record.centerline, origin)  # (R, 2)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    s0 = arc[int(np.argmin(np.linalg.norm(line, axis=1)))]
    keep = (arc >= s0 - ROAD_BEHIND_M) & (arc <= s0 + ROAD_AHEAD_M)
    rows.ragged["road_centerline"].append(line[keep])
    rows.counts["road"].append(int(keep.sum()))
    ps["road_half_width"].append(record.half_width_m)
    ps["scene_label"].append(record.scene_labels.get(scene.token, ""))
    n = 0
    for stop in record.stop_lines:
        a, b = _local_points(np.stack([stop.a, stop.b]), origin)
        if min(np.linalg.norm(a), np.linalg.norm(b)) > STOP_LINE_RANGE_M:
            continue
        red = np.zeros(NUM_STEPS, bool)
        for k, f in steps:
            red[k] = f.lights.get(stop.lane_connector_id, False)  # a light the frame does not list: not red
        rows.ragged["stop_line"].append(np.concatenate([a, b])[None])
        rows.ragged["stop_red"].append(red[None])
        n += 1
    rows.counts["stop"].append(n)


def _local_points(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(M, 2) global points -> the frame of ``origin`` (x, y, heading)."""
    with_heading = np.concatenate([points, np.zeros((len(points), 1))], axis=1)
    return absolute_to_relative_se2(with_heading, origin)[:, :2]


_EMPTY = {"box_step": ((0,), np.int8), "box_pose": ((0, 3), np.float64), "box_size": ((0, 2), np.float64),
          "box_class": ((0,), np.int8), "box_track": ((0,), np.int32), "road_centerline": ((0, 2), np.float64),
          "stop_line": ((0, 4), np.float64), "stop_red": ((0, NUM_STEPS), bool)}


def _arrays(rows: _Rows) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for name, values in rows.per_sample.items():
        out[name] = np.asarray(values)
    out["token"] = out["token"].astype(str)
    out["log_name"] = out["log_name"].astype(str)
    out["scene_label"] = out["scene_label"].astype(str)
    for name, parts in rows.ragged.items():
        shape, dtype = _EMPTY[name]
        out[name] = np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype)
    for kind, counts in rows.counts.items():
        out[f"{kind}_offsets"] = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return out
