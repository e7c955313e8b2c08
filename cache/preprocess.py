"""What a cache's crops are: the camera image resized and centre-cropped (paper App. B.1), the intrinsics K' of
the crop (App. B.2), and the cache's record of that preprocessing (its ``preprocess`` attribute), so that the
build, the trainer's checkpoints and the NAVSIM agent cut every image the same way.

Pixel convention (``wamcore.rigid``): continuous image coordinates have the image's top-left *corner* at (0, 0),
pixel (col i, row j) covers [i, i+1) x [j, j+1). Under this convention ``cv2.resize`` (INTER_AREA and
INTER_LINEAR both align pixel areas: dst centre x' + 0.5 = (x + 0.5) * s) is exactly the scaling ``u' = s * u``,
and a crop is exactly the shift ``u'' = u' - offset``; this is why the paper's K' formula (App. B.2) is exact
here. (With OpenCV's other convention, pixel centres on integers, the scaling would be off by 0.5 * (1 - s)
px, 0.38 px at 1920 -> 455. NAVSIM/nuPlan do not document which one their K uses; the difference stays
below half a crop pixel.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from cache.errors import CachePreprocessError
from cache.sample import CROP_HW, RESIZE_HW, SOURCE_HW
from wamcore.config import ConfigError
from wamcore.pil_bicubic import resize_uint8

_INTERPOLATION = {"area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR}
# Pillow's bicubic, bit for bit (wamcore.nn.pil_resize): what the Hugging Face DINOv2 image processor of the
# public Latent-WAM release does to a raw camera frame before its centre crop.
PIL_BICUBIC = "pil_bicubic"


@dataclass(frozen=True)
class PreprocessConfig:
    """Resize then centre-crop; all sizes are (height, width) pairs in pixels."""

    source_hw: tuple[int, int] = SOURCE_HW
    """(H, W) of the camera images as stored (NAVSIM: 1080x1920); other sizes raise a CachePreprocessError."""
    resize_hw: tuple[int, int] = RESIZE_HW
    """(H, W) after the resize (paper App. B.1)."""
    crop_hw: tuple[int, int] = CROP_HW
    """(H, W) of the centre crop (paper App. B.1); must fit inside resize_hw."""
    interpolation: str = "area"
    """Resize filter: cv2's "area" (default: an anti-aliased box filter, right for a 4.2x downscale; it keeps
    blob centroids exact) or "linear" (samples 2x2 source pixels, aliases at this scale); the paper does not
    say which it used. "pil_bicubic": Pillow's bicubic with its anti-aliasing support, as the public
    Latent-WAM release's image processor resizes a raw frame (shorter side to 256, then the same centre crop):
    the crops its released weights see (``model.variant: released``). All three map pixel areas onto pixel
    areas, so K' below is exact for each."""

    def __post_init__(self) -> None:
        for name in ("source_hw", "resize_hw", "crop_hw"):
            value = getattr(self, name)
            if (
                not isinstance(value, (tuple, list))
                or len(value) != 2
                or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0 for v in value)
            ):
                raise ConfigError(f"expected a (height, width) pair of positive integers, got {value!r}", key=name)
            object.__setattr__(self, name, (int(value[0]), int(value[1])))
        (rh, rw), (ch, cw) = self.resize_hw, self.crop_hw
        if cw > rw or ch > rh:
            raise ConfigError(
                f"crop_hw {self.crop_hw} must fit inside resize_hw {self.resize_hw}: "
                "lower crop_hw or raise resize_hw",
                key="crop_hw",
            )
        if self.interpolation not in (*_INTERPOLATION, PIL_BICUBIC):
            raise ConfigError(
                f"expected one of {sorted([*_INTERPOLATION, PIL_BICUBIC])}, got {self.interpolation!r}",
                key="interpolation",
            )

    @property
    def scale(self) -> tuple[float, float]:
        """(s_x, s_y) = resize / source (paper App. B.2)."""
        return (self.resize_hw[1] / self.source_hw[1], self.resize_hw[0] / self.source_hw[0])


def crop_offsets(cfg: PreprocessConfig) -> tuple[int, int]:
    """(o_x, o_y): the integer pixel offsets of the centre crop in the resized image, ``(resize - crop) // 2``.

    The paper writes Delta = (resize - crop) / 2, which is 3.5 px in x at its sizes (455 -> 448); a pixel
    grid can only be cut at whole pixels, so the crop starts at column 3 and K' subtracts the 3 px that
    were actually cut (using 3.5 would put K' half a pixel off the stored pixels). Equal to the paper's
    value whenever resize - crop is even (y: 16).
    """
    (rh, rw), (ch, cw) = cfg.resize_hw, cfg.crop_hw
    return ((rw - cw) // 2, (rh - ch) // 2)


def preprocess_image(image: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """Resize a (H, W, 3) uint8 image to ``resize_hw`` and centre-crop it to ``crop_hw``.

    Returns a C-contiguous (crop_h, crop_w, 3) uint8 array.
    """
    sh, sw = cfg.source_hw
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise CachePreprocessError(f"expected a (H, W, 3) uint8 image, got {image.shape} {image.dtype}")
    if image.shape[:2] != (sh, sw):
        raise CachePreprocessError(
            f"expected an image of {sw}x{sh} (the source size), got {image.shape[1]}x{image.shape[0]}: "
            "set the source size (wam-cache build --source-size WxH) to the size of the stored images"
        )
    rh, rw = cfg.resize_hw
    if (rh, rw) == (sh, sw):
        resized = image
    elif cfg.interpolation == PIL_BICUBIC:
        resized = _pil_bicubic(image, (rh, rw))
    else:
        # cv2 takes the destination size as (width, height)
        resized = cv2.resize(image, (rw, rh), interpolation=_INTERPOLATION[cfg.interpolation])  # (rh, rw, 3)
    ox, oy = crop_offsets(cfg)
    ch, cw = cfg.crop_hw
    return np.ascontiguousarray(resized[oy : oy + ch, ox : ox + cw])


def _pil_bicubic(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Pillow's bicubic resize of a (H, W, 3) uint8 image to ``hw``, bit for bit (``wamcore.pil_bicubic``),
    with the pass order of Pillow before version 13 (the release's pinned environment); for NAVSIM's
    1920x1080 -> 455x256 every version resamples horizontally first."""
    return resize_uint8(image, hw, order="horizontal_first")


def adjust_intrinsics(intrinsics: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """K' of the crop from K of the source image, paper App. B.2: f'_x = f_x s_x, c'_x = c_x s_x - o_x,
    f'_y = f_y s_y, c'_y = c_y s_y - o_y, with (o_x, o_y) = :func:`crop_offsets`.

    Accepts (..., 3, 3); computed as ``A @ K`` with A = [[s_x, 0, -o_x], [0, s_y, -o_y], [0, 0, 1]], which is
    the paper's formula for a pinhole K (and also scales a skew term consistently). Returns float64.
    """
    k = np.asarray(intrinsics, dtype=np.float64)
    if k.shape[-2:] != (3, 3):
        raise ValueError(f"expected K of shape (..., 3, 3), got {k.shape}")
    sx, sy = cfg.scale
    ox, oy = crop_offsets(cfg)
    a = np.array([[sx, 0.0, -ox], [0.0, sy, -oy], [0.0, 0.0, 1.0]])
    return a @ k


def preprocess_record(pp: PreprocessConfig) -> dict[str, Any]:
    """The cache's record of the preprocessing (its ``preprocess`` attribute). The ``*_size_wh`` keys are
    on-disk keys of format 1 and hold (width, height) pairs: they stay as they are so that caches (and the
    plan fingerprint over this record) keep their bytes; code uses (height, width) ``*_hw`` everywhere else."""
    return {"source_size_wh": [pp.source_hw[1], pp.source_hw[0]],
            "resize_size_wh": [pp.resize_hw[1], pp.resize_hw[0]],
            "crop_size_wh": [pp.crop_hw[1], pp.crop_hw[0]], "interpolation": pp.interpolation,
            "crop": "centre, integer offsets (resize - crop) // 2", "normalization": "none (uint8 RGB)",
            "teacher_pose_input": "camera-to-world relative to view 0 (OpenCV axes)"}


def preprocess_from_record(record: Any, *, source: str) -> PreprocessConfig:
    """The PreprocessConfig a ``preprocess_record`` describes (a cache's, or the one a checkpoint kept of its
    training cache), so that images met later (an agent's raw camera images) are cut exactly as the training
    crops were. ``source`` names where the record came from, for the error."""
    keys = ("source_size_wh", "resize_size_wh", "crop_size_wh", "interpolation")
    if not isinstance(record, dict) or any(k not in record for k in keys):
        raise CachePreprocessError(f"no usable preprocessing record (expected the keys {list(keys)}, got {record!r})",
                                   path=source)
    try:
        hw = {k: (int(record[k][1]), int(record[k][0])) for k in keys[:3]}  # on disk (width, height)
        return PreprocessConfig(source_hw=hw["source_size_wh"], resize_hw=hw["resize_size_wh"],
                                crop_hw=hw["crop_size_wh"], interpolation=record["interpolation"])
    except (TypeError, ValueError, IndexError) as exc:
        raise CachePreprocessError(f"preprocessing record {record!r} does not describe a resize and crop ({exc})",
                                   path=source) from None
