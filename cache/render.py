"""``inspect --render``: a picture of one sample, to check pixels and calibration by eye.

The current frame's camera crops are drawn side by side (camera order of the cache), with the ground-truth
trajectory projected into the front view. Trajectory poses are rear-axle positions on the ground: the point
``(x, y, 0)`` in the current ego frame; it is mapped to the camera with ego->cam = inv(cam2ego) and to pixels
with the crop's K' (the stored intrinsics), so a correct K' and extrinsic put the dots on the road ahead.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cache.errors import CacheValueError
from cache.reader import CacheReader

TRAJECTORY_BGR = (255, 0, 255)  # magenta: rare in road scenes, easy to find in tests
FRONT_CAMERA = "CAM_F0"


def project_trajectory(trajectory: np.ndarray, intrinsics: np.ndarray,
                       cam2ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and depth (N,) of trajectory points (N, 3: x, y, heading) at z = 0 in the ego frame."""
    pts = np.zeros((len(trajectory), 4))
    pts[:, 0], pts[:, 1], pts[:, 3] = trajectory[:, 0], trajectory[:, 1], 1.0  # (N, 4) homogeneous, z = 0
    ego2cam = np.linalg.inv(np.asarray(cam2ego, np.float64))
    p_cam = pts @ ego2cam.T  # (N, 4)
    z = p_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = p_cam[:, :3] @ np.asarray(intrinsics, np.float64).T
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


def _sample_index(reader: CacheReader, sample: str | int) -> int:
    """The index of ``sample`` (a token or an index 0..N-1; a negative index is refused naming 0..N-1)."""
    return reader.resolve_sample(sample)  # a token or an index; a clear error naming the range or closest tokens


def render_sample(path: str | Path, sample: str | int, out: str | Path,
                  storage_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Draw ``sample`` of the cache at ``path`` (a directory or a URL) to the local image file ``out``."""
    reader = CacheReader(path, images=True, features=False, storage_options=storage_options)
    i = _sample_index(reader, sample)
    s = reader[i]
    layout = reader.layout
    t = int(s["current_index"])
    cams = list(layout.cameras)
    front = cams.index(FRONT_CAMERA) if FRONT_CAMERA in cams else len(cams) // 2
    H, W = layout.crop_hw
    panels = [cv2.cvtColor(s["images"][t, m], cv2.COLOR_RGB2BGR) for m in range(len(cams))]

    visible = 0
    # Unknown calibration (NaN in the store, zeros from the reader: a frame without cameras, or a cache imported
    # from the Latent-WAM release, which stores none) cannot project anything: the crops are drawn alone.
    calibrated = abs(float(np.linalg.det(np.asarray(s["cam2ego"][t, front], np.float64)))) > 0
    if bool(s["trajectory_valid"]) and calibrated:
        uv, z = project_trajectory(s["trajectory"], s["intrinsics"][t, front], s["cam2ego"][t, front])
        keep = z > 1e-3
        pts = [tuple(int(round(v)) for v in p) for p in uv[keep]]
        img = panels[front]
        # Solid colour, no anti-aliasing: every drawn pixel has exactly TRAJECTORY_BGR.
        for a, b in zip(pts[:-1], pts[1:]):
            cv2.line(img, a, b, TRAJECTORY_BGR, 2, lineType=cv2.LINE_8)
        for p in pts:
            cv2.circle(img, p, 3, TRAJECTORY_BGR, -1, lineType=cv2.LINE_8)
        visible = sum(0 <= p[0] < W and 0 <= p[1] < H for p in pts)
    for m, name in enumerate(cams):
        cv2.putText(panels[m], name, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    canvas = np.concatenate(panels, axis=1)  # (H, M * W, 3)
    footer = np.zeros((22, canvas.shape[1], 3), np.uint8)
    token = reader.tokens[i]
    cv2.putText(footer, f"sample {i} token {token} command {int(s['command'])} "
                f"frames {s['frame_mask'].astype(int).tolist()}",
                (6, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    canvas = np.concatenate([canvas, footer], axis=0)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), canvas):
        raise CacheValueError("cannot write the rendered image (unsupported extension or unwritable folder)", path=out)
    return {"out": str(out), "sample": i, "token": token, "front_camera": cams[front],
            "front_view_x": [front * W, (front + 1) * W], "trajectory_points_in_view": int(visible)}
