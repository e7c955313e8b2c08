"""Failure pictures: for each scene kind, the samples where the model does worst, drawn so that one glance
shows why (``wam-train eval --render-worst N --out DIR``).

An average score hides the scenes that pull it down; a number per scene does not say what went wrong. Each
picture puts side by side what the model saw and what it did:

* on top, the current frame's camera crops from the feature cache, exactly as stored (camera order of the
  cache, names in a strip below them);
* below left, a bird's-eye view in the current ego (rear-axle) frame, x forward pointing up, y left pointing
  left, at a fixed scale (``BEV_M_PER_PX``: -10..60 m ahead, +-25 m sideways) with a grid every 10 m: the
  ground-truth, model, ego-status-MLP and constant-velocity trajectories (those given) as polylines from the
  ego with a dot per pose; with a metric cache, also the road edges (centre line +- half width), the stop lines
  (red while their light is red at the current frame, else green), the boxes of the current frame (vehicles,
  trailers = ``generic_object``, barriers incl. gate doors) and the ego's own box at the origin;
* below right, the title lines: group, rank, token, the badness the pictures are ranked by, the model's
  sub-scores (NC DAC TLC EP TTC C score) and each planner's L2@4s to the ground truth, in its colour (the
  legend).

Everything is drawn with OpenCV in solid colours without anti-aliasing (the module constants), so every
pixel of a trajectory has its planner's colour exactly. The caller passes the plans, scores and groups; this
module reads only the cache's crops.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from cache.metric_cache import MetricCache
from cache.reader import CacheReader
from cache.sample import NUM_TRAJECTORY_POSES

from latentwam.driving_score import ABBREVIATIONS, DEFAULT_CONFIG, box_corners
from latentwam.errors import LatentWAMError

# Bird's-eye view: 70 m (x = -10..60) over BEV_HEIGHT_PX rows, 50 m (y = +-25) over BEV_WIDTH_PX columns.
BEV_X_MIN_M, BEV_X_MAX_M = -10.0, 60.0
BEV_Y_HALF_M = 25.0
BEV_HEIGHT_PX = 448
BEV_M_PER_PX = (BEV_X_MAX_M - BEV_X_MIN_M) / BEV_HEIGHT_PX  # 0.15625 m per pixel (6.4 px per m)
BEV_WIDTH_PX = int(round(2 * BEV_Y_HALF_M / BEV_M_PER_PX))  # 320
GRID_STEP_M = 10.0
TEXT_PANEL_MIN_WIDTH_PX = 480
CAPTION_HEIGHT_PX = 18

# Colours (BGR), each used for one thing only.
BGR = tuple[int, int, int]
BACKGROUND_BGR = (32, 32, 32)
GRID_BGR = (70, 70, 70)
GRID_TEXT_BGR = (120, 120, 120)
TEXT_BGR = (235, 235, 235)
GT_BGR = (255, 255, 255)  # white
MODEL_BGR = (255, 0, 255)  # magenta
EGO_MLP_BGR = (0, 165, 255)  # orange
CONSTANT_VELOCITY_BGR = (255, 200, 0)  # light blue
ROAD_EDGE_BGR = (0, 220, 220)  # yellow
STOP_RED_BGR = (0, 0, 255)
STOP_GREEN_BGR = (0, 255, 0)
VEHICLE_BGR = (230, 140, 60)
TRAILER_BGR = (40, 110, 170)  # generic_object: the world's trailers
BARRIER_BGR = (170, 150, 255)  # barrier: the gate doors among them
OTHER_BOX_BGR = (150, 150, 150)
EGO_BOX_BGR = (200, 200, 200)

# Drawn planners, in drawing order (the model last: on top), with their colours and legend names.
PLANNER_STYLE: dict[str, tuple[BGR, str]] = {
    "constant_velocity": (CONSTANT_VELOCITY_BGR, "constant velocity"),
    "ego_mlp": (EGO_MLP_BGR, "ego-status MLP"),
    "model": (MODEL_BGR, "model"),
}
BOX_STYLE = {"vehicle": VEHICLE_BGR, "generic_object": TRAILER_BGR, "barrier": BARRIER_BGR}
_Line = tuple[str, tuple[BGR, ...]]  # a text line and the colour swatches in front of it (the legend)
MAP_LEGEND: tuple[_Line, ...] = (
    ("road edge", (ROAD_EDGE_BGR,)), ("stop line, light red / green", (STOP_RED_BGR, STOP_GREEN_BGR)),
    ("vehicle", (VEHICLE_BGR,)), ("trailer (generic_object)", (TRAILER_BGR,)),
    ("barrier (gate doors)", (BARRIER_BGR,)), ("other box / ego", (OTHER_BOX_BGR, EGO_BOX_BGR)))

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_LINE_PX = 20


class FailurePictureError(LatentWAMError):
    """The failure pictures cannot be drawn: inputs that do not fit together, or an unwritable output."""


def render_worst(out_dir: str | Path, n: int, *, cache: str | Path, sample_index: np.ndarray,
                 tokens: Sequence[str], plans: dict[str, np.ndarray], gt: np.ndarray,
                 groups: dict[str, np.ndarray], badness: np.ndarray, badness_name: str,
                 sub_scores: dict[str, np.ndarray] | None = None,
                 metric_cache: MetricCache | None = None,
                 rows: np.ndarray | None = None) -> list[dict]:
    """Write, for every group with samples, its min(n, count) worst samples (largest ``badness``; ties: lower
    position first; NaN last) as ``out_dir/<group>/<rank:02d>_<token>.png`` (rank 1 = worst; spaces and
    slashes of the group name become ``_``). Returns one record per picture: group, rank, token,
    sample_index, badness, path. FailurePictureError (a ValueError) for inputs that do not fit together or a
    picture that cannot be written."""
    sample_index, badness = _check_inputs(n, sample_index, tokens, plans, gt, groups, badness, sub_scores,
                                          metric_cache, rows)
    out_dir = Path(out_dir)
    chosen = {g: worst_positions(np.asarray(m, bool), badness, n) for g, m in groups.items()}
    if not any(len(c) for c in chosen.values()):
        return []
    reader = CacheReader(cache, images=True, features=False)
    if len(sample_index) and (sample_index.min() < 0 or sample_index.max() >= len(reader)):
        raise FailurePictureError(f"sample_index holds indices outside the cache's 0..{len(reader) - 1} "
                                  f"(got {int(sample_index.min())}..{int(sample_index.max())})")
    records = []
    for group, positions in chosen.items():
        for rank, j in enumerate(positions, start=1):
            path = out_dir / safe_name(group) / f"{rank:02d}_{safe_name(str(tokens[j]))}.png"
            row = int(rows[j]) if rows is not None and metric_cache is not None else -1
            crops = _crops_row(reader, int(sample_index[j]))
            bev = bev_panel({k: v[j] for k, v in plans.items()}, gt[j], metric_cache, row)
            lines = _title_lines(group, rank, str(tokens[j]), int(sample_index[j]), float(badness[j]),
                                 badness_name, {k: v[j] for k, v in (sub_scores or {}).items()},
                                 {k: v[j] for k, v in plans.items()}, gt[j], metric_cache, row)
            _write_png(path, _compose(crops, bev, lines))
            records.append({"group": group, "rank": rank, "token": str(tokens[j]),
                            "sample_index": int(sample_index[j]), "badness": float(badness[j]), "path": str(path)})
    return records


def worst_positions(mask: np.ndarray, badness: np.ndarray, n: int) -> np.ndarray:
    """Positions (K,) of the min(n, mask.sum()) samples of ``mask`` (N,) with the largest ``badness`` (N,),
    worst first; ties by lower position, NaN after every number."""
    idx = np.flatnonzero(mask)  # (C,)
    bad = badness[idx]
    key = np.where(np.isnan(bad), np.inf, -bad)  # ascending: worst first, NaN last
    order = np.lexsort((idx, key))
    return idx[order[:max(0, n)]]


def safe_name(name: str) -> str:
    """``name`` with spaces and slashes replaced by ``_`` (a folder or file name); "_" for an empty one."""
    for ch in (" ", "/", "\\"):
        name = name.replace(ch, "_")
    return name or "_"


def _check_shape(name: str, arr: np.ndarray, expected: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.shape != expected:
        raise FailurePictureError(f"{name} has shape {arr.shape}; expected {expected}")
    return arr


def _check_inputs(n: int, sample_index: np.ndarray, tokens: Sequence[str], plans: dict[str, np.ndarray],
                  gt: np.ndarray, groups: dict[str, np.ndarray], badness: np.ndarray,
                  sub_scores: dict[str, np.ndarray] | None, metric_cache: MetricCache | None,
                  rows: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(sample_index (N,) int64, badness (N,) float64) after checking every argument against N."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise FailurePictureError(f"n must be a non-negative int, got {n!r}")
    sample_index = np.asarray(sample_index)
    if sample_index.ndim != 1 or not (np.issubdtype(sample_index.dtype, np.integer) or sample_index.size == 0):
        raise FailurePictureError(f"sample_index must be a (N,) int array, got shape {sample_index.shape} "
                                  f"dtype {sample_index.dtype}")
    N, T = len(sample_index), NUM_TRAJECTORY_POSES
    if len(tokens) != N:
        raise FailurePictureError(f"tokens has {len(tokens)} entries; expected {N} (one per sample_index)")
    for name, arr in plans.items():
        _check_shape(f"plans[{name!r}]", arr, (N, T, 3))
    _check_shape("gt", gt, (N, T, 3))
    for name, arr in groups.items():
        _check_shape(f"groups[{name!r}]", arr, (N,))
    badness = _check_shape("badness", badness, (N,)).astype(np.float64)
    for name, arr in (sub_scores or {}).items():
        _check_shape(f"sub_scores[{name!r}]", arr, (N,))
    if (rows is None) != (metric_cache is None):
        raise FailurePictureError("metric_cache and rows go together: pass both or neither")
    if rows is not None and metric_cache is not None:
        r = _check_shape("rows", rows, (N,))
        if np.any(r >= metric_cache.num_samples) or np.any(r < -1):
            raise FailurePictureError(f"rows holds rows outside the metric cache's -1..{metric_cache.num_samples - 1}")
    return sample_index.astype(np.int64), badness


def _crops_row(reader: CacheReader, i: int) -> tuple[np.ndarray, list[str]]:
    """The current frame's crops of cache sample ``i`` side by side, BGR (H, M * W, 3), and the camera names."""
    s = reader[i]
    t = int(s["current_index"])
    images = s["images"][t]  # (M, H, W, 3) RGB
    panels = [cv2.cvtColor(np.ascontiguousarray(images[m]), cv2.COLOR_RGB2BGR) for m in range(len(images))]
    return np.concatenate(panels, axis=1), list(reader.layout.cameras)


def to_bev_px(xy: np.ndarray) -> np.ndarray:
    """(K, 2) ego-frame points (x forward, y left, metres) -> (K, 2) int32 BEV pixels (column, row), clipped
    far outside the panel (OpenCV clips the rest)."""
    col = (BEV_Y_HALF_M - xy[:, 1]) / BEV_M_PER_PX
    row = (BEV_X_MAX_M - xy[:, 0]) / BEV_M_PER_PX
    px = np.stack([col, row], axis=-1)
    return np.clip(np.round(px), -4 * BEV_HEIGHT_PX, 5 * BEV_HEIGHT_PX).astype(np.int32)


def bev_panel(plans: dict[str, np.ndarray], gt: np.ndarray, metric_cache: MetricCache | None = None,
              row: int = -1) -> np.ndarray:
    """The bird's-eye view (BEV_HEIGHT_PX, BEV_WIDTH_PX, 3) BGR of one sample: the grid, the metric cache's
    map and boxes at ``row`` (none for -1), the ego box, gt (8, 3) and the drawn planners' (8, 3) plans."""
    img = np.full((BEV_HEIGHT_PX, BEV_WIDTH_PX, 3), BACKGROUND_BGR, np.uint8)
    _draw_grid(img)
    if metric_cache is not None and row >= 0:
        _draw_map(img, metric_cache, row)
        _draw_boxes(img, metric_cache, row)
    ego = DEFAULT_CONFIG  # the score's own ego box (nuPlan's Pacifica), its centre ahead of the rear axle
    _draw_box(img, np.array([ego.rear_axle_to_center_m, 0.0, 0.0]), ego.ego_length_m, ego.ego_width_m, EGO_BOX_BGR)
    _draw_trajectory(img, gt, GT_BGR)
    for name, (colour, _label) in PLANNER_STYLE.items():
        if name in plans:
            _draw_trajectory(img, plans[name], colour)
    return img


def _draw_grid(img: np.ndarray) -> None:
    """Grid lines every GRID_STEP_M with their distances (x ahead on the left edge, y at the bottom)."""
    for x in np.arange(np.ceil(BEV_X_MIN_M / GRID_STEP_M), np.floor(BEV_X_MAX_M / GRID_STEP_M) + 1) * GRID_STEP_M:
        (_, r), = to_bev_px(np.array([[x, 0.0]]))
        cv2.line(img, (0, int(r)), (BEV_WIDTH_PX - 1, int(r)), GRID_BGR, 1, cv2.LINE_8)
        cv2.putText(img, f"{x:.0f}", (2, int(r) - 2), _FONT, 0.35, GRID_TEXT_BGR, 1, cv2.LINE_8)
    for y in np.arange(-np.floor(BEV_Y_HALF_M / GRID_STEP_M), np.floor(BEV_Y_HALF_M / GRID_STEP_M) + 1) * GRID_STEP_M:
        (c, _), = to_bev_px(np.array([[0.0, y]]))
        cv2.line(img, (int(c), 0), (int(c), BEV_HEIGHT_PX - 1), GRID_BGR, 1, cv2.LINE_8)
        if y != 0:
            cv2.putText(img, f"{y:+.0f}", (int(c) + 2, BEV_HEIGHT_PX - 4), _FONT, 0.35, GRID_TEXT_BGR, 1,
                        cv2.LINE_8)


def _draw_map(img: np.ndarray, mc: MetricCache, row: int) -> None:
    """The road edges (centre line (R, 2) offset by +- half width) and the stop lines (L, 4) of ``row``."""
    a = mc.arrays
    line = np.asarray(a["road_centerline"][mc.rows("road", row)], np.float64)  # (R, 2)
    if bool(a["has_map"][row]) and len(line) >= 2 and np.isfinite(a["road_half_width"][row]):
        tangent = np.gradient(line, axis=0)  # (R, 2)
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=-1)  # (R, 2) to the left
        for side in (1.0, -1.0):
            edge = line + side * float(a["road_half_width"][row]) * normal
            cv2.polylines(img, [to_bev_px(edge)], False, ROAD_EDGE_BGR, 2, cv2.LINE_8)
    stops = mc.rows("stop", row)
    for seg, red in zip(a["stop_line"][stops], a["stop_red"][stops]):  # (4,), (9,)
        p = to_bev_px(np.asarray(seg, np.float64).reshape(2, 2))
        colour = STOP_RED_BGR if bool(red[0]) else STOP_GREEN_BGR
        cv2.line(img, (int(p[0, 0]), int(p[0, 1])), (int(p[1, 0]), int(p[1, 1])), colour, 3, cv2.LINE_8)


def _draw_boxes(img: np.ndarray, mc: MetricCache, row: int) -> None:
    """The boxes of ``row`` seen at step 0 (the current frame), coloured by class."""
    a, sl = mc.arrays, mc.rows("box", row)
    classes = mc.box_classes
    for step, pose, size, cls in zip(a["box_step"][sl], a["box_pose"][sl], a["box_size"][sl], a["box_class"][sl]):
        if int(step) != 0:
            continue
        name = classes[int(cls)] if 0 <= int(cls) < len(classes) else ""
        _draw_box(img, np.asarray(pose, np.float64), float(size[0]), float(size[1]),
                  BOX_STYLE.get(name, OTHER_BOX_BGR))


def _draw_box(img: np.ndarray, pose: np.ndarray, length: float, width: float, colour: BGR) -> None:
    """A rotated rectangle (the score's ``box_corners``): centre and yaw ``pose`` (3,), ``length`` along the
    yaw, ``width`` across; a line from the centre to the front edge shows the heading."""
    if not np.all(np.isfinite(pose)) or not np.isfinite(length * width):
        return
    cv2.polylines(img, [to_bev_px(box_corners(pose[0], pose[1], pose[2], length, width))], True, colour, 1,
                  cv2.LINE_8)
    front = pose[:2] + [np.cos(pose[2]) * length / 2, np.sin(pose[2]) * length / 2]
    p = to_bev_px(np.stack([pose[:2], front]))
    cv2.line(img, (int(p[0, 0]), int(p[0, 1])), (int(p[1, 0]), int(p[1, 1])), colour, 1, cv2.LINE_8)


def _draw_trajectory(img: np.ndarray, poses: np.ndarray, colour: BGR) -> None:
    """Poses (8, 3) as a polyline from the ego (the origin) with a dot per pose; non-finite poses skipped."""
    xy = np.asarray(poses, np.float64)[:, :2]
    xy = np.concatenate([np.zeros((1, 2)), xy[np.all(np.isfinite(xy), axis=1)]])  # (K + 1, 2)
    px = to_bev_px(xy)
    cv2.polylines(img, [px], False, colour, 2, cv2.LINE_8)
    for c, r in px[1:]:
        cv2.circle(img, (int(c), int(r)), 3, colour, -1, cv2.LINE_8)


def l2_at_4s(plan: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Distance (m) between the last (4 s) positions of ``plan`` and ``gt`` (..., 8, 3) -> (...); NaN if
    unknown."""
    return np.linalg.norm(np.asarray(plan, np.float64)[..., -1, :2] - np.asarray(gt, np.float64)[..., -1, :2],
                          axis=-1)


def _fmt(v: float) -> str:
    return "n/a" if not np.isfinite(v) else f"{v:.2f}"


def _title_lines(group: str, rank: int, token: str, sample: int, badness: float, badness_name: str,
                 sub_scores: dict[str, np.ndarray], plans: dict[str, np.ndarray], gt: np.ndarray,
                 mc: MetricCache | None, row: int) -> list[_Line]:
    """The text panel's lines (text, swatch colours)."""
    lines: list[_Line] = [(f"{group}  #{rank}", ()), (f"token {token}  sample {sample}", ()),
                          (f"{badness_name} = {_fmt(badness)}", ())]
    if mc is not None and row >= 0 and str(mc.arrays["scene_label"][row]):
        lines.append((f"world label: {mc.arrays['scene_label'][row]}", ()))
    scores = [f"{ABBREVIATIONS.get(k, k)} {_fmt(float(sub_scores[k]))}"
              for k in [*ABBREVIATIONS, *(k for k in sub_scores if k not in ABBREVIATIONS)] if k in sub_scores]
    for start in range(0, len(scores), 4):
        lines.append(("  ".join(scores[start:start + 4]), ()))
    lines.append(("L2@4s vs ground truth:", ()))
    lines.append(("ground truth", (GT_BGR,)))
    for name in [*PLANNER_STYLE, *sorted(k for k in plans if k not in PLANNER_STYLE)]:
        if name in plans:
            colour, label = PLANNER_STYLE[name] if name in PLANNER_STYLE else (None, name)
            lines.append((f"{label}  {_fmt(float(l2_at_4s(plans[name], gt)))} m", (colour,) if colour else ()))
    if mc is not None and row >= 0:
        lines.extend(MAP_LEGEND)
    return lines


def _text_panel(lines: list[_Line], height: int, width: int) -> np.ndarray:
    """(height, width, 3) BGR: one line per entry, the swatches of its colours in front of the text."""
    img = np.full((height, width, 3), BACKGROUND_BGR, np.uint8)
    for k, (text, colours) in enumerate(lines):
        y = 22 + k * _LINE_PX
        x = 10
        for colour in colours:
            cv2.line(img, (x, y - 5), (x + 22, y - 5), colour, 3, cv2.LINE_8)
            x += 30
        cv2.putText(img, text, (x, y), _FONT, 0.5, TEXT_BGR, 1, cv2.LINE_AA)
    return img


def _compose(crops: tuple[np.ndarray, list[str]], bev: np.ndarray,
             lines: list[_Line]) -> np.ndarray:
    """The picture: the crops row (H, M * W) at the top-left, a strip of camera names, then the BEV panel and
    the text panel side by side."""
    row, cameras = crops
    H, MW = row.shape[:2]
    width = max(MW, BEV_WIDTH_PX + TEXT_PANEL_MIN_WIDTH_PX)
    bottom_h = max(BEV_HEIGHT_PX, 22 + len(lines) * _LINE_PX)
    canvas = np.full((H + CAPTION_HEIGHT_PX + bottom_h, width, 3), BACKGROUND_BGR, np.uint8)
    canvas[:H, :MW] = row
    W = MW // max(1, len(cameras))
    for m, name in enumerate(cameras):
        cv2.putText(canvas, name, (m * W + 6, H + 13), _FONT, 0.45, TEXT_BGR, 1, cv2.LINE_AA)
    top = H + CAPTION_HEIGHT_PX
    canvas[top:top + BEV_HEIGHT_PX, :BEV_WIDTH_PX] = bev
    canvas[top:, BEV_WIDTH_PX:] = _text_panel(lines, bottom_h, width - BEV_WIDTH_PX)
    return canvas


def bev_origin_px(crops_height: int) -> tuple[int, int]:
    """(top row, left column) of the BEV panel in a picture whose crops are ``crops_height`` pixels high."""
    return crops_height + CAPTION_HEIGHT_PX, 0


def _write_png(path: Path, image: np.ndarray) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        ok = cv2.imwrite(str(path), image)
    except (OSError, cv2.error) as exc:
        raise FailurePictureError(f"cannot write the picture {path} ({exc})") from exc
    if not ok:
        raise FailurePictureError(f"cannot write the picture {path}")
