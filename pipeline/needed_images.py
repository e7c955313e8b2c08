"""Which camera images a split's Latent-WAM samples need, and which of them are absent under the data root.

NAVSIM's navtrain sensor download ships images only for each navtrain scene's current and history frames
(about 445 GB instead of the ~2.1 TB of the full trainval sensor blobs). A Latent-WAM sample also needs the
images of its future frames (offsets +4 and +8 of ``cache.sample.FRAME_OFFSETS``: 2 s and 4 s ahead), which
the world-model and alignment losses predict; those frames come only with the full trainval camera archives.
:func:`needed_images` lists, for every sample the cache build would make from a split, the image of every
configured camera at every frame offset, and whether it exists under ``<data_root>/sensor_blobs``.

The samples are those of the cache build itself: the split is resolved and the scenes filtered by
:mod:`pipeline.splits` and the samples planned by :mod:`pipeline.build_plan`, so the list is exactly what a
``wam-cache build`` of the same split reads. No image is opened; only file existence is checked.

Paths are relative to ``<data_root>/sensor_blobs``: ``<data_split>/<camera data_path>``, where a log entry's
``data_path`` is ``<log>/<camera>/<file>.jpg`` in OpenScene (and the build reads
``sensor_blobs/<data_split>/<data_path>``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from navsim_io.logs import logs_dir, resolve_data_root

from .build_config import BuildConfig
from .build_plan import check_logs_exist, scan_and_plan
from .errors import SplitError
from .splits import SampleConfig, SceneFilter, resolve_split, resolve_split_file

__all__ = ["NeededImage", "NeededImages", "needed_images", "format_summary", "write_list",
           "OPENSCENE_ARCHIVE_PREFIX"]

#: The folder OpenScene's sensor archives (openscene_sensor_<split>_camera_<k>.tgz) hold the data splits in:
#: a camera image is the member ``openscene-v1.1/sensor_blobs/<data_split>/<log>/<camera>/<file>.jpg``.
OPENSCENE_ARCHIVE_PREFIX = "openscene-v1.1/sensor_blobs/"


@dataclass(frozen=True)
class NeededImage:
    """One camera image some sample needs."""

    path: str  # relative to <data_root>/sensor_blobs: "<data_split>/<log>/<camera>/<file>.jpg"
    offsets: tuple[int, ...]  # the frame offsets (of cache.sample.FRAME_OFFSETS) at which samples use it, sorted
    missing: bool  # no file at <data_root>/sensor_blobs/<path>


@dataclass
class NeededImages:
    """The images a split's samples need, sorted by path, each once."""

    data_root: Path
    data_split: str
    frame_offsets: tuple[int, ...]
    cameras: tuple[str, ...]
    num_samples: int
    num_frames: int  # distinct log frames the samples reference
    unusable_frames: int  # referenced frames whose log entry is unusable: the build reads no image of them
    images: list[NeededImage] = field(default_factory=list)

    @property
    def missing(self) -> list[NeededImage]:
        return [im for im in self.images if im.missing]

    def missing_per_offset(self) -> dict[int, int]:
        """Missing images needed at each offset; an image needed at several offsets counts under each."""
        counts = {o: 0 for o in self.frame_offsets}
        for im in self.missing:
            for o in im.offsets:
                counts[o] += 1
        return counts


def needed_images(*, split: str | None = None, split_file: str | Path | None = None, data_split: str | None = None,
                  data_root: str | Path | None = None, devkit_root: str | Path | None = None,
                  sample: SampleConfig = SampleConfig(), progress: bool = False, workers: int = 1) -> NeededImages:
    """The images the samples of ``split`` (or the scene filter ``split_file``) need, as the cache build makes
    them. Raises the pipeline's typed errors: SplitError for an unknown split, DataRootError for a missing data
    root or log folder, LogReadError for absent or unreadable logs. A missing sensor folder is not an error:
    every image is then missing. ``workers`` processes scan and plan the logs (the result is the same)."""
    root = resolve_data_root(data_root)
    # The build's own configuration: its split checks, scene scan and sample planning decide the samples.
    cfg = BuildConfig(out="", split=split, split_file=str(split_file) if split_file is not None else None,
                      data_split=data_split, data_root=str(root),
                      devkit_root=str(devkit_root) if devkit_root is not None else None,
                      sample=sample, progress=progress, workers=workers)
    resolved_split, scene_filter = _resolve(cfg, root)
    check_logs_exist(logs_dir(root, resolved_split), scene_filter.log_names)
    _, sample_plan = scan_and_plan(cfg, root, resolved_split, scene_filter)
    frames, samples = sample_plan.frames, sample_plan.samples
    offsets_of: dict[str, set[int]] = {}
    unusable: set[tuple[str, int]] = set()
    for _spec, keys in samples:
        for off, key in zip(sample.frame_offsets, keys):
            if key is None:
                continue  # the offset falls outside the log: the cache stores a missing frame, no image
            record = frames[key].record
            if record is None:
                unusable.add(key)
                continue
            for cam in sample.cameras:
                offsets_of.setdefault(f"{resolved_split}/{record.cameras[cam].data_path}", set()).add(off)
    blobs = root / "sensor_blobs"
    images = [NeededImage(p, tuple(sorted(offs)), not (blobs / p).is_file()) for p, offs in sorted(offsets_of.items())]
    return NeededImages(root, resolved_split, tuple(sample.frame_offsets), tuple(sample.cameras), len(samples),
                        len(frames), len(unusable), images)


def _resolve(cfg: BuildConfig, root: Path) -> tuple[str, SceneFilter]:
    """(data_split, scene filter) as the build resolves them, without requiring the sensor folder to exist."""
    if cfg.split is not None:
        resolved, scene_filter = resolve_split(cfg.split, cfg.devkit_root)
        if cfg.data_split is not None and cfg.data_split != resolved:
            raise SplitError(f"split {cfg.split!r} reads data split {resolved!r}, not --data-split {cfg.data_split!r}")
        return resolved, scene_filter
    assert cfg.split_file is not None  # BuildConfig requires exactly one of split / split_file
    return resolve_split_file(cfg.split_file, root, cfg.data_split)


def format_summary(result: NeededImages) -> str:
    """One line: how many images are needed and missing, and the missing ones per frame offset."""
    per_offset = ", ".join(f"{o:+d}: {n}" if o else f"0: {n}" for o, n in result.missing_per_offset().items())
    line = (f"{len(result.images)} images needed ({result.num_samples} samples, {result.num_frames} frames x "
            f"{len(result.cameras)} cameras, data split {result.data_split!r}), {len(result.missing)} missing; "
            f"missing per frame offset: {per_offset}")
    if result.unusable_frames:
        line += f"; {result.unusable_frames} frames with an unusable log entry are not listed (the build reads none)"
    return line


def write_list(path: str | Path, images: Sequence[NeededImage], prefix: str = OPENSCENE_ARCHIVE_PREFIX) -> None:
    """``path`` gets one ``<prefix><image path>`` per line, nothing else, so ``tar -x -T path`` reads it."""
    text = "".join(f"{prefix}{im.path}\n" for im in images)
    Path(path).write_text(text)
