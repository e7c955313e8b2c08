"""Camera images of NAVSIM / OpenScene logs: ``sensor_blobs/<data_split>/<data_path>``, decoded to RGB.

:func:`image_path_problem` says whether a log's ``data_path`` may be read at all (it must stay inside the sensor
root); :func:`load_image` decodes one image as NAVSIM's PIL load does (libjpeg-turbo) and raises a typed
:class:`~navsim_io.errors.ImageError` naming the file and token for a missing, truncated, corrupt or wrongly
sized image.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import simplejpeg

from .errors import ImageError

_JPEG_SOI = b"\xff\xd8"
_JPEG_EOI = b"\xff\xd9"


def image_path_problem(data_path: str) -> str | None:
    """Why ``data_path`` may not be read as an image of the sensor root, or None when it may.

    Camera paths in a log are relative to the sensor root: an absolute one, or one whose ``..`` climb out of
    it, would read any file of the machine. Checked on the path as written (no symlink is followed), so a
    sensor folder that is itself a symlink onto another disk keeps working."""
    if os.path.isabs(data_path) or Path(data_path).drive:
        return f"image path {data_path!r} is absolute; camera paths must be relative to the sensor root"
    if os.path.normpath(data_path).split(os.sep)[0] == os.pardir:
        return f"image path {data_path!r} climbs out of the sensor root with '..'"
    return None


def load_image(
    sensor_root: str | Path,
    data_path: str,
    *,
    token: str | None = None,
    expected_hw: tuple[int, int] | None = None,
) -> np.ndarray:
    """Decode ``sensor_root / data_path`` to a (H, W, 3) uint8 RGB array (as NAVSIM's PIL load).

    Raises ImageError (naming the path and token) when the path leaves the sensor root (the file is not
    opened), the file is missing, truncated (a JPEG without its end marker: decoders would silently fill the
    rest with grey), corrupt (libjpeg's "Corrupt JPEG data" warnings: a decoder would return wrong pixels),
    undecodable, or not of ``expected_hw`` (height, width) when that is given.
    """
    path = Path(sensor_root) / data_path
    outside = image_path_problem(data_path)
    if outside:
        raise ImageError(outside, path=path, token=token)
    try:
        data = path.read_bytes()
    except FileNotFoundError as exc:
        raise ImageError("image not found", path=path, token=token) from exc
    except OSError as exc:
        raise ImageError(f"cannot read image: {exc.strerror or exc}", path=path, token=token) from exc
    if data[:2] == _JPEG_SOI:
        rgb = _decode_jpeg(data, path, token)
    else:
        bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR) if data else None
        if bgr is None:
            raise ImageError(f"cannot decode image ({len(data)} bytes)", path=path, token=token)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if expected_hw is not None and rgb.shape[:2] != tuple(expected_hw):
        raise ImageError(  # sizes read WxH here, as image tools and --source-size write them
            f"expected a {expected_hw[1]}x{expected_hw[0]} image, got {rgb.shape[1]}x{rgb.shape[0]}",
            path=path, token=token,
        )
    return rgb


def _decode_jpeg(data: bytes, path: Path, token: str | None) -> np.ndarray:
    """A JPEG decoded to RGB by libjpeg-turbo with its warnings as errors (simplejpeg's ``strict``): damaged
    entropy-coded data makes libjpeg warn ("Corrupt JPEG data: ...") and return wrong pixels, which a
    decoder that only prints the warning (OpenCV) hands on as a good image. Same pixels as OpenCV's decode
    (both libjpeg-turbo, accurate integer DCT, fancy upsampling)."""
    if _JPEG_EOI not in data[-64:]:
        raise ImageError(f"JPEG is truncated (no end-of-image marker; {len(data)} bytes)", path=path, token=token)
    try:
        return simplejpeg.decode_jpeg(data, colorspace="RGB", strict=True)
    except ValueError as exc:
        raise ImageError(f"corrupt JPEG data ({exc}; {len(data)} bytes)", path=path, token=token) from None
