"""Which frames of a cache's samples have images and features, and which loss terms the samples get.

Computed from the small arrays only (``sample_frames``, ``frame_valid``, ``ego_status``,
``sample_trajectory`` and the frame table's ``reason``); images and features are never read, so this is cheap
on any cache size. The per-term rules are the trainer's loss masks (docs/design.md "Loss masks") written over
whole samples instead of batches:

* L_traj: the target is finite and, with ``traj_missing_camera="drop"``, the current frame is valid.
* L_align: a frame the projector predicts (all frames with the world model on, the current one with it off)
  is valid (images and teacher features).
* L_wm: a frame i >= 1 (0-based over the offsets) is valid and some frame j < i is valid.
* L_ego: a frame i >= 1 has a finite ego status (images not needed).

A frame is *valid* when it exists (the sample reaches it in its log) and ``frame_valid`` is set: all cameras
decoded and finite teacher features. A cache built without a teacher (``--teacher none``) has valid frames
(all cameras decoded) but no features: no sample gets L_align and the ``features`` coverage is 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from cache import schema
from cache._store import open_array, open_root, read_layout, read_whole
from cache.errors import CacheIncompleteError
from cache.index import read_frames_table
from cache.location import CacheLocation, as_location

IMAGE_REASONS = (schema.REASON_OK, schema.REASON_NONFINITE_FEATURES)
"""Frame reasons under which every camera image was decoded (the teacher may still have failed)."""

TERMS = ("traj", "align", "wm", "ego")

FUTURE_IMAGES_WARN_FRACTION = 0.05
"""The build warns when the frames at some positive offset lack images for more than this share of samples."""


@dataclass(frozen=True)
class CoverageArrays:
    """Per-sample and per-frame flags of a cache, everything coverage needs."""

    frame_offsets: tuple[int, ...]
    sample_frames: np.ndarray  # (N, T) int: frame index per offset, -1 where the log does not reach
    frame_valid: np.ndarray  # (F,) bool: all cameras decoded and finite teacher features
    frame_has_images: np.ndarray  # (F,) bool: all cameras decoded
    ego_finite: np.ndarray  # (F,) bool: finite ego status
    trajectory_finite: np.ndarray  # (N,) bool: all 8 target poses finite
    has_features: bool = True  # False: a cache built without a teacher (no frame has features)

    @property
    def frame_has_features(self) -> np.ndarray:
        """(F,) bool: the frame is valid and has teacher features."""
        return self.frame_valid & self.has_features

    @property
    def current_index(self) -> int:
        return self.frame_offsets.index(0)

    def per_sample(self, flags: np.ndarray, samples: np.ndarray | None) -> np.ndarray:
        """``flags`` (F,) looked up at each sample's frames: (N', T) bool, False where the frame is missing."""
        fr = self.sample_frames if samples is None else self.sample_frames[samples]
        exists = fr >= 0
        return exists & np.asarray(flags, bool)[np.where(exists, fr, 0)]


def read_coverage_arrays(path: str | Path | CacheLocation) -> CoverageArrays:
    """The flags of the finalized cache at ``path`` (the frame reasons are final only after finalize)."""
    loc = as_location(path)
    if not loc.isfile(schema.MANIFEST):
        raise CacheIncompleteError("coverage needs a finalized cache (frame statuses are final then)",
                                   path=loc.display())
    group = open_root(loc, mode="r")
    layout = read_layout(group)

    def arr(name: str) -> np.ndarray:  # a damaged chunk: CacheDamagedError naming the store, array and chunk
        return read_whole(open_array(group, name, loc.display()), name, loc.display())

    frames = read_frames_table(loc)
    return coverage_arrays(layout.frame_offsets, arr(schema.SAMPLE_FRAMES), arr(schema.FRAME_VALID),
                           frames.reason, arr(schema.EGO_STATUS), arr(schema.SAMPLE_TRAJECTORY),
                           has_features=layout.features)


def coverage_arrays(frame_offsets: tuple[int, ...], sample_frames: np.ndarray, frame_valid: np.ndarray,
                    frame_reasons: list[str], ego_status: np.ndarray, sample_trajectory: np.ndarray,
                    *, has_features: bool = True) -> CoverageArrays:
    """CoverageArrays from the arrays as stored (``ego_status`` (F, 8), ``sample_trajectory`` (N, 8, 3));
    ``has_features`` False for a cache built without a teacher."""
    traj = np.asarray(sample_trajectory, np.float32)
    return CoverageArrays(
        frame_offsets=tuple(int(o) for o in frame_offsets),
        sample_frames=np.asarray(sample_frames, np.int64),
        frame_valid=np.asarray(frame_valid, bool),
        frame_has_images=np.isin(np.asarray(frame_reasons, dtype=object), IMAGE_REASONS).astype(bool),
        ego_finite=np.asarray(np.isfinite(np.asarray(ego_status, np.float32)).all(axis=-1)),
        trajectory_finite=np.asarray(np.isfinite(traj.reshape(len(traj), -1)).all(axis=1)),
        has_features=has_features,
    )


def _fraction(flags: np.ndarray) -> float:
    return float(flags.mean()) if flags.size else 0.0


def frame_offset_coverage(arrays: CoverageArrays, samples: np.ndarray | None = None) -> dict[str, dict[str, float]]:
    """For each frame offset (keys: the offsets as strings, e.g. "-3", "0", "4", "8") the fraction of the
    samples (all, or the indices ``samples``) whose frame there exists, has images, and has teacher features:
    ``{"exists": f, "images": f, "features": f}``."""
    fr = arrays.sample_frames if samples is None else arrays.sample_frames[samples]
    exists = fr >= 0
    images = arrays.per_sample(arrays.frame_has_images, samples)
    features = arrays.per_sample(arrays.frame_has_features, samples)
    return {str(off): {"exists": _fraction(exists[:, t]), "images": _fraction(images[:, t]),
                       "features": _fraction(features[:, t])}
            for t, off in enumerate(arrays.frame_offsets)}


def supervision_units(arrays: CoverageArrays, samples: np.ndarray | None = None, *, world_model: bool = True,
                      traj_missing_camera: Literal["drop", "keep"] = "drop") -> dict[str, np.ndarray]:
    """The loss masks per sample (module doc): ``traj`` (N',), ``align`` (N', T') with T' = T with the world
    model on and 1 (the current frame) with it off, ``wm`` and ``ego`` (N', T-1) for frames 1..T-1."""
    valid = arrays.per_sample(arrays.frame_valid, samples)  # (N', T)
    cur = arrays.current_index
    traj = arrays.trajectory_finite if samples is None else arrays.trajectory_finite[samples]
    if traj_missing_camera == "drop":
        traj = traj & valid[:, cur]
    aligned = arrays.per_sample(arrays.frame_has_features, samples)  # valid frames that have features
    align = aligned if world_model else aligned[:, cur:cur + 1]
    seen = np.logical_or.accumulate(valid[:, :-1], axis=1)  # some valid frame j <= i - 1
    wm = valid[:, 1:] & seen
    ego = arrays.per_sample(arrays.ego_finite, samples)[:, 1:]
    return {"traj": traj, "align": align, "wm": wm, "ego": ego}


def supervision_coverage(arrays: CoverageArrays, samples: np.ndarray | None = None, *, world_model: bool = True,
                         traj_missing_camera: Literal["drop", "keep"] = "drop") -> dict[str, float]:
    """The fraction of the samples (all, or the indices ``samples``) that get each loss term (``traj``,
    ``align``, ``wm``, ``ego``) under the trainer's loss masks. A sample gets L_align, L_wm or L_ego when at
    least one of its units (frames, predicted frames, predicted ego tokens) is in the term's mask.
    ``world_model=False``: only the current frame is aligned (``wm`` and ``ego`` are still computed as if
    the world model ran; without it those terms do not exist)."""
    units = supervision_units(arrays, samples, world_model=world_model, traj_missing_camera=traj_missing_camera)
    got = {k: (v if v.ndim == 1 else np.asarray(v.any(axis=1))) for k, v in units.items()}
    return {k: _fraction(got[k]) for k in TERMS}


def missing_future_images(offset_coverage: dict[str, dict[str, float]],
                          threshold: float = FUTURE_IMAGES_WARN_FRACTION) -> dict[str, float]:
    """Positive offsets whose frames lack images (missing or existing without images) for more than
    ``threshold`` of the samples: offset -> that fraction."""
    return {off: 1.0 - c["images"] for off, c in offset_coverage.items()
            if int(off) > 0 and 1.0 - c["images"] > threshold}


def future_images_warning(offset_coverage: dict[str, dict[str, float]]) -> str | None:
    """The build's warning, in words, when future frames lack images (None when they have them)."""
    missing = missing_future_images(offset_coverage)
    if not missing:
        return None
    shares = ", ".join(f"+{off}: {frac:.0%}" for off, frac in missing.items())
    return (f"future frames lack images ({shares} of samples): the world model loss L_wm has no target for "
            "those frames and L_align no teacher features there, so both are trained on fewer frames (a term with "
            "no covered sample at all makes wam-train refuse to start). The navtrain sensor download ships only "
            "current and history frames; the future frames come from the full trainval sensor blobs — run "
            "`wam-cache needed-images --split navtrain --missing-only` to list them")
