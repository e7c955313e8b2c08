"""What an OpenScene log entry says about the world around the ego: its annotated boxes (``anns``) and its
traffic-light states (``traffic_lights``), validated, for the metric cache (``pipeline.metric_cache``).

OpenScene's ``anns`` (one entry per frame, in that frame's ego (rear-axle) frame, x forward, y left):
``gt_boxes`` (K, 7) float ``[x, y, z, length, width, height, yaw]``, ``gt_names`` (K,) class names (nuPlan's
tracked-object types: ``vehicle``, ``pedestrian``, ``bicycle``, ``traffic_cone``, ``barrier``, ``czone_sign``,
``generic_object``), ``track_tokens`` (K,) strings that stay an object's own from frame to frame.
``traffic_lights`` is a list of ``(lane_connector_id, is_red)`` pairs (nuPlan's status 2 = red).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import FrameError

#: nuPlan's tracked-object types as OpenScene names them in ``gt_names``.
BOX_CLASSES: tuple[str, ...] = ("vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign",
                                "generic_object")


@dataclass(frozen=True)
class FrameBoxes:
    """One frame's annotated boxes in its own ego frame."""

    pose: np.ndarray  # (K, 3) float64 centre (x, y) and yaw
    size: np.ndarray  # (K, 2) float64 length, width
    class_index: np.ndarray  # (K,) int8 index into BOX_CLASSES
    track: tuple[str, ...]  # (K,) track tokens


def frame_boxes(raw: dict[str, Any], *, path: str | Path | None = None) -> FrameBoxes:
    """The validated ``anns`` of one raw log entry (no ``anns`` or an empty one: no boxes). FrameError naming
    the log and token for boxes of the wrong shape, non-finite values, or a class nuPlan does not know."""
    token = raw.get("token") if isinstance(raw.get("token"), str) else None
    anns = raw.get("anns")
    if anns is None or (isinstance(anns, dict) and not anns):
        return FrameBoxes(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0, np.int8), ())
    if not isinstance(anns, dict):
        raise FrameError(f"anns is a {type(anns).__name__}, expected a dict", path=path, token=token)
    try:
        boxes = np.asarray(anns["gt_boxes"], dtype=np.float64)
        names = [str(n) for n in anns["gt_names"]]
        tracks = tuple(str(t) for t in anns["track_tokens"])
    except KeyError as exc:
        raise FrameError(f"anns has no {exc.args[0]!r}", path=path, token=token) from exc
    except (TypeError, ValueError) as exc:
        raise FrameError(f"anns.gt_boxes is not a (K, 7) array of numbers ({exc})", path=path, token=token) from exc
    if boxes.size == 0:
        boxes = boxes.reshape(0, 7)
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise FrameError(f"anns.gt_boxes has shape {boxes.shape}, expected (K, 7)", path=path, token=token)
    if not (len(boxes) == len(names) == len(tracks)):
        raise FrameError(f"anns holds {len(boxes)} boxes, {len(names)} names and {len(tracks)} track tokens; "
                         "expected one of each per object", path=path, token=token)
    if not np.isfinite(boxes).all():
        raise FrameError("anns.gt_boxes holds a non-finite value", path=path, token=token)
    unknown = sorted({n for n in names if n not in BOX_CLASSES})
    if unknown:
        raise FrameError(f"anns.gt_names holds unknown classes {unknown}; known: {list(BOX_CLASSES)}",
                         path=path, token=token)
    class_index = np.array([BOX_CLASSES.index(n) for n in names], np.int8)
    return FrameBoxes(boxes[:, [0, 1, 6]].copy(), boxes[:, [3, 4]].copy(), class_index, tracks)


def frame_traffic_lights(raw: dict[str, Any], *, path: str | Path | None = None) -> dict[int, bool]:
    """lane connector id -> is red, from one raw log entry's ``traffic_lights`` (absent: none). FrameError
    for an entry that is not an (id, is_red) pair."""
    token = raw.get("token") if isinstance(raw.get("token"), str) else None
    out: dict[int, bool] = {}
    for item in raw.get("traffic_lights") or ():
        try:
            lane, red = item
            out[int(lane)] = bool(red)
        except (TypeError, ValueError) as exc:
            raise FrameError(f"traffic_lights entry {item!r} is not a (lane_connector_id, is_red) pair",
                             path=path, token=token) from exc
    return out
