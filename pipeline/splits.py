"""Splits, NAVSIM scene windows and Latent-WAM samples.

* :func:`resolve_split` reads NAVSIM's own split files from a devkit checkout
  (``navsim/planning/script/config/common/train_test_split/NAME.yaml`` for ``data_split`` and the
  ``defaults: - scene_filter: X`` entry, ``.../train_test_split/scene_filter/X.yaml`` for the filter);
  :func:`resolve_split_file` takes a scene-filter YAML directly. The YAML reading itself is
  ``wamcore.scene_filter`` (shared with the trainer's validation split); its errors become SplitError here.
* :func:`filter_scenes` reproduces ``navsim.common.dataloader.filter_scenes`` (navsim's
  ``SceneFilter`` semantics):
  windows ``frames[i:i+num_frames]`` for i = 0, frame_interval, ...; drop short windows; drop windows
  whose current frame (index num_history_frames-1) has no roadblock_ids when ``has_route``; keep only
  listed current-frame tokens when ``tokens`` is set; a dict keyed by token; stop at ``max_scenes``.
  It returns frame *indices* into the log instead of the frame dicts, so memory stays small.
  Two deliberate differences, both only visible in corner cases: logs are taken in sorted file-name
  order (NAVSIM uses ``Path.iterdir()`` order, which depends on the file system and so changes which
  scenes ``max_scenes`` keeps), and only ``*.pkl`` files are read (NAVSIM would try to unpickle any file).
* :func:`build_sample` turns a scene's current frame into a Latent-WAM sample: frames at the offsets
  (-3, 0, +4, +8) x 0.5 s and the 8-pose trajectory target at 0.5 .. 4.0 s (NAVSIM SE(2) math).
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from cache import sample as contract
from navsim_io.errors import DataRootError, DuplicateTokenError, FrameError
from navsim_io.logs import ALL_CAMERAS, FrameRecord, load_log, logs_dir
from wamcore import scene_filter as _sf
from wamcore.scene_filter import DEVKIT_ROOT_ENV, SPLIT_CONFIG_DIR, SceneFilter, SceneFilterError
from wamcore.progress import Progress
from wamcore.rigid import absolute_to_relative_se2

from .errors import SampleError, SplitError
from .log_pool import LogPool

__all__ = ["DEVKIT_ROOT_ENV", "SPLIT_CONFIG_DIR", "SceneFilter", "load_scene_filter", "resolve_devkit_root",
           "available_splits", "resolve_split", "find_data_split", "resolve_split_file", "Scene", "filter_scenes",
           "resolve_scenes", "SampleConfig", "SampleSpec", "build_sample", "check_unique_tokens",
           "TIMESTAMP_STEP_TOLERANCE_S", "sample_timestamp_problem"]

#: What `wam-cache build` can do instead when no devkit checkout is found.
_DEVKIT_HINT = "or pass --devkit-root, or give a scene filter YAML with --split-file"


# ---------------------------------------------------------------------------------------------------
# Scene filter YAML and split resolution: read by wamcore.scene_filter, reported as the pipeline's SplitError


@contextmanager
def _as_split_error() -> Iterator[None]:
    try:
        yield
    except SceneFilterError as exc:
        raise SplitError(exc.detail, path=exc.path) from exc


def load_scene_filter(yaml_path: str | Path) -> SceneFilter:
    """A SceneFilter from NAVSIM's scene-filter YAML; Hydra keys are ignored, unknown keys are errors."""
    with _as_split_error():
        return _sf.load_scene_filter(yaml_path)


def resolve_devkit_root(devkit_root: str | Path | None = None) -> Path:
    """The NAVSIM devkit checkout: ``devkit_root`` or ``$NAVSIM_DEVKIT_ROOT``; must hold the split files."""
    with _as_split_error():
        return _sf.resolve_devkit_root(devkit_root, hint=_DEVKIT_HINT)


def available_splits(devkit_root: str | Path | None = None) -> list[str]:
    with _as_split_error():
        return _sf.available_splits(devkit_root, hint=_DEVKIT_HINT)


def resolve_split(name: str, devkit_root: str | Path | None = None) -> tuple[str, SceneFilter]:
    """(data_split, SceneFilter) of NAVSIM split ``name`` (e.g. navtrain -> ("trainval", ...))."""
    with _as_split_error():
        return _sf.resolve_split(name, devkit_root, hint=_DEVKIT_HINT)


def find_data_split(data_root: str | Path, log_names: Sequence[str] | None) -> str:
    """The ``navsim_logs`` subfolder holding all of ``log_names`` (for a split file given without --data-split)."""
    logs_root = Path(data_root) / "navsim_logs"
    if not logs_root.is_dir():
        raise DataRootError("not an OpenScene data root: no navsim_logs/ folder", path=data_root)
    if not log_names:
        raise SplitError("the scene filter lists no log_names, so the data split cannot be inferred: pass --data-split")
    candidates = []
    for sub in sorted(p for p in logs_root.iterdir() if p.is_dir()):
        if all((sub / f"{log}.pkl").is_file() for log in log_names):
            candidates.append(sub.name)
    if len(candidates) == 1:
        return candidates[0]
    if len(candidates) > 1:
        raise SplitError(f"the listed logs are in several data splits {candidates}: pass --data-split", path=logs_root)
    subfolders = [s for s in logs_root.iterdir() if s.is_dir()]
    missing = [log for log in log_names if not any((s / f"{log}.pkl").is_file() for s in subfolders)]
    if missing:
        raise SplitError(
            f"{len(missing)} listed log(s) are in no navsim_logs/ subfolder, e.g. {missing[:3]}", path=logs_root
        )
    raise SplitError("the listed logs are spread over several data splits: pass --data-split", path=logs_root)


def resolve_split_file(
    split_file: str | Path, data_root: str | Path, data_split: str | None = None
) -> tuple[str, SceneFilter]:
    """(data_split, SceneFilter) for a scene-filter YAML given directly (``--split-file``)."""
    scene_filter = load_scene_filter(split_file)
    if data_split is None:
        data_split = find_data_split(data_root, scene_filter.log_names)
    return data_split, scene_filter


# ---------------------------------------------------------------------------------------------------
# Scene windows


@dataclass(frozen=True)
class Scene:
    """One NAVSIM scene: a window of one log, keyed by its current frame's token."""

    token: str
    log_name: str
    log_path: Path
    frame_indices: tuple[int, ...]  # window indices into the log's frame list
    current_index: int  # log index of the current frame (frame_indices[num_history_frames - 1])
    data_split: str | None = None


def filter_scenes(
    logs_dir: str | Path,
    scene_filter: SceneFilter,
    *,
    data_split: str | None = None,
    progress: bool = False,
    pool: LogPool | None = None,
) -> list[Scene]:
    """NAVSIM's ``filter_scenes`` over ``logs_dir`` (= navsim_logs/<data_split>), as Scene index windows.

    ``data_split`` is recorded in every Scene. Raises DataRootError for a missing folder, LogReadError for
    a bad pickle, FrameError for a frame without ``token`` / ``roadblock_ids`` and DuplicateTokenError (naming
    both entries) when two frames of the logs read share a token: NAVSIM keys scenes by token, so one of the
    two would silently replace the other. ``pool``'s processes read the logs (pipeline.log_pool; default: this
    process); the scenes, the errors and where ``max_scenes`` stops are the same for any number.
    """
    log_files = _wanted_log_files(Path(logs_dir), scene_filter)
    tokens = frozenset(scene_filter.tokens) if scene_filter.tokens is not None else None
    scenes: dict[str, Scene] = {}  # by token (unique: checked below)
    seen: dict[str, tuple[Path, int]] = {}  # every token of the logs read -> (log, index) of its entry
    jobs = [_LogScanJob(p, scene_filter, tokens, data_split) for p in log_files]
    with Progress(len(log_files), "scan logs", unit="logs", enabled=progress) as bar:
        for scan in (pool or LogPool()).map(_scan_log, jobs, what="log scan"):
            check_unique_tokens(seen, scan.log_path, scan.tokens)
            for sc in scan.scenes:
                scenes[sc.token] = sc
                if scene_filter.max_scenes is not None and len(scenes) >= scene_filter.max_scenes:
                    return list(scenes.values())
            if scan.error is not None:
                raise scan.error
            bar.update(1)
    return list(scenes.values())


@dataclass(frozen=True)
class _LogScanJob:
    log_path: Path
    scene_filter: SceneFilter
    tokens: frozenset[str] | None  # the filter's tokens (all when None)
    data_split: str | None


@dataclass(frozen=True)
class _LogScan:
    """One log's part of the scan: its entries' tokens (None where not a string), its scenes in window order
    and the error that stopped it after those scenes (raised only if the merge gets that far)."""

    log_path: Path
    tokens: list[str | None]
    scenes: list[Scene]
    error: FrameError | None


def _scan_log(job: _LogScanJob) -> _LogScan:
    frames = load_log(job.log_path)
    tokens = [t if isinstance(t := f.get("token"), str) else None for f in frames]
    scenes: list[Scene] = []
    try:
        _add_log_scenes(scenes, job.log_path, frames, job.scene_filter, job.tokens, job.data_split)
    except FrameError as exc:
        return _LogScan(job.log_path, tokens, scenes, exc)
    return _LogScan(job.log_path, tokens, scenes, None)


def check_unique_tokens(seen: dict[str, tuple[Path, int]], log_path: Path, tokens: Sequence[str | None]) -> None:
    """Add the tokens of one log's entries (None where an entry has no string token: left to the frame checks)
    to ``seen``; DuplicateTokenError naming both entries when a token is there already (in this log or an
    earlier one)."""
    for i, token in enumerate(tokens):
        if token is None:
            continue
        first = seen.setdefault(token, (log_path, i))
        if first != (log_path, i):
            raise DuplicateTokenError(token, path=first[0], index=first[1], other_path=log_path, other_index=i)


def _wanted_log_files(logs_dir: Path, scene_filter: SceneFilter) -> list[Path]:
    """The ``*.pkl`` logs in ``logs_dir`` the filter's ``log_names`` select (all when None), sorted by name."""
    if not logs_dir.is_dir():
        raise DataRootError("log folder does not exist", path=logs_dir)
    log_files = sorted(p for p in logs_dir.iterdir() if p.name.endswith(".pkl") and p.is_file())
    if scene_filter.log_names is not None:
        wanted = set(scene_filter.log_names)
        log_files = [p for p in log_files if p.name.replace(".pkl", "") in wanted]
    return log_files


def _add_log_scenes(scenes: list[Scene], log_path: Path, frames: list[dict], scene_filter: SceneFilter,
                    tokens: frozenset[str] | None, data_split: str | None) -> None:
    """Append the scenes of one log (those whose token is in ``tokens``, all when None) to ``scenes``, in window
    order."""
    log_name = log_path.name.replace(".pkl", "")
    num_frames = scene_filter.num_frames
    cur = scene_filter.current_window_index
    step = scene_filter.frame_interval
    assert step is not None  # SceneFilter fills it in (num_frames when the YAML leaves it out)
    for start in range(0, len(frames), step):
        if start + num_frames > len(frames):
            continue  # window shorter than num_frames
        current = frames[start + cur]
        try:
            # NAVSIM reads roadblock_ids only when has_route is set, then the token.
            if scene_filter.has_route and len(current["roadblock_ids"]) == 0:
                continue
            token = current["token"]
        except KeyError as exc:
            raise FrameError(
                f"frame {start + cur} has no {exc.args[0]!r}", path=log_path, token=current.get("token")
            ) from exc
        if tokens is not None and token not in tokens:
            continue
        scenes.append(Scene(
            token=token,
            log_name=log_name,
            log_path=log_path,
            frame_indices=tuple(range(start, start + num_frames)),
            current_index=start + cur,
            data_split=data_split,
        ))


def resolve_scenes(
    data_root: str | Path,
    *,
    split: str | None = None,
    split_file: str | Path | None = None,
    data_split: str | None = None,
    devkit_root: str | Path | None = None,
    progress: bool = False,
) -> tuple[str, SceneFilter, list[Scene]]:
    """``--split NAME`` or ``--split-file PATH [--data-split S]`` -> (data_split, filter, scenes)."""
    if (split is None) == (split_file is None):
        raise SplitError("give exactly one of --split NAME and --split-file PATH")
    if split is not None:
        resolved_split, scene_filter = resolve_split(split, devkit_root)
        if data_split is not None and data_split != resolved_split:
            raise SplitError(f"split {split!r} reads data split {resolved_split!r}, not --data-split {data_split!r}")
        data_split = resolved_split
    else:
        assert split_file is not None  # exactly one of the two (checked above)
        data_split, scene_filter = resolve_split_file(split_file, data_root, data_split)
    scenes = filter_scenes(logs_dir(data_root, data_split), scene_filter, data_split=data_split, progress=progress)
    return data_split, scene_filter, scenes


# ---------------------------------------------------------------------------------------------------
# Latent-WAM samples


def _steps(seconds: float, name: str) -> int:
    steps = seconds / contract.FRAME_INTERVAL_S
    if seconds <= 0 or abs(steps - round(steps)) > 1e-9:
        raise SplitError(
            f"{name} must be a positive multiple of the log's {contract.FRAME_INTERVAL_S} s frame interval, "
            f"got {seconds}"
        )
    return int(round(steps))


@dataclass(frozen=True)
class SampleConfig:
    """Which frames form a Latent-WAM sample and what its target is."""

    frame_offsets: tuple[int, ...] = contract.FRAME_OFFSETS
    """Frame offsets from the current frame, in units of frame_interval_s (T = 4 frames, paper §4.1)."""
    num_trajectory_poses: int = contract.NUM_TRAJECTORY_POSES
    """Target poses (NAVSIM: 8 poses over 4 s)."""
    trajectory_interval_s: float = contract.POSE_INTERVAL_S
    frame_interval_s: float = contract.FRAME_INTERVAL_S
    cameras: tuple[str, ...] = contract.CAMERAS
    """View order of every sample (paper: left, front, right)."""

    def __post_init__(self) -> None:
        offsets = tuple(int(o) for o in self.frame_offsets)
        if not offsets or 0 not in offsets or any(b <= a for a, b in zip(offsets, offsets[1:])):
            raise SplitError(f"frame_offsets must be strictly increasing and contain 0, got {self.frame_offsets}")
        object.__setattr__(self, "frame_offsets", offsets)
        if self.num_trajectory_poses < 1:
            raise SplitError(f"num_trajectory_poses must be >= 1, got {self.num_trajectory_poses}")
        _steps(self.trajectory_interval_s, "trajectory_interval_s")
        _steps(self.frame_interval_s, "frame_interval_s")
        cams = tuple(self.cameras)
        unknown = [c for c in cams if c not in ALL_CAMERAS]
        if not cams or unknown or len(set(cams)) != len(cams):
            raise SplitError(f"cameras must be distinct names from {ALL_CAMERAS}, got {self.cameras}")
        object.__setattr__(self, "cameras", cams)

    @property
    def frame_step(self) -> int:
        """Log frames per unit of frame_offsets."""
        return _steps(self.frame_interval_s, "frame_interval_s")

    @property
    def trajectory_step(self) -> int:
        return _steps(self.trajectory_interval_s, "trajectory_interval_s")

    @property
    def current_position(self) -> int:
        """Index t of offset 0 within the sample's T frames."""
        return self.frame_offsets.index(0)

    @property
    def future_frames_needed(self) -> int:
        """Log frames after the current one that the trajectory target needs."""
        return self.num_trajectory_poses * self.trajectory_step


@dataclass(frozen=True)
class SampleSpec:
    """One Latent-WAM sample: which log frames it uses and its target."""

    token: str
    log_name: str
    current_log_index: int
    frame_log_indices: tuple[int, ...]  # per offset; -1 where the offset falls outside the log
    trajectory: np.ndarray  # (num_trajectory_poses, 3) float64 (x, y, heading) relative to the current pose
    command: int  # index of the current frame's driving command in cache.sample.COMMAND_NAMES


TIMESTAMP_STEP_TOLERANCE_S = 0.05
"""How far one log step may be from the log's 0.5 s: NAVSIM logs are nuPlan's 20 Hz frames taken every 10th,
so a step is 0.5 s give or take one 20 Hz tick (0.05 s); anything further is a gap, a jump or a swap."""


def sample_timestamp_problem(frames: Sequence[FrameRecord], spec: SampleSpec, cfg: SampleConfig = SampleConfig()
                             ) -> str | None:
    """Why the sample's frames are not at the times its offsets and targets say, or None when they are: every
    step between consecutive log frames from its first frame to its last target frame must be
    ``contract.FRAME_INTERVAL_S`` within ``TIMESTAMP_STEP_TOLERANCE_S``."""
    traj_last = spec.current_log_index + cfg.future_frames_needed
    lo = min(i for i in spec.frame_log_indices if i >= 0)
    hi = max(traj_last, max(spec.frame_log_indices))
    ts = np.array([frames[i].timestamp for i in range(lo, hi + 1)], np.int64)  # µs
    steps_s = np.diff(ts) / 1e6
    bad = np.flatnonzero(np.abs(steps_s - contract.FRAME_INTERVAL_S) > TIMESTAMP_STEP_TOLERANCE_S)
    if not bad.size:
        return None
    i = lo + int(bad[0])
    return (f"log frames {i} -> {i + 1} (tokens {frames[i].token} -> {frames[i + 1].token}) are "
            f"{steps_s[bad[0]]:.3f} s apart, expected {contract.FRAME_INTERVAL_S} s +- {TIMESTAMP_STEP_TOLERANCE_S} s"
            + (f" ({bad.size} such steps in the window)" if bad.size > 1 else ""))


def build_sample(frames: Sequence[FrameRecord], current_index: int, cfg: SampleConfig = SampleConfig()) -> SampleSpec:
    """The Latent-WAM sample whose current frame is ``frames[current_index]`` (``frames`` = the whole log).

    Offsets outside the log get index -1 (the cache stores them as missing frames). The trajectory frames
    current+step .. current+N*step must exist: NAVSIM windows (num_future_frames >= 8) always contain
    them; otherwise a SampleError is raised rather than a target with holes.
    """
    n = len(frames)
    if not 0 <= current_index < n:
        raise SampleError(f"current index {current_index} outside the log's {n} frames")
    current = frames[current_index]
    step = cfg.frame_step
    frame_log_indices = tuple(
        idx if 0 <= (idx := current_index + off * step) < n else -1 for off in cfg.frame_offsets
    )
    traj_idx = [current_index + (k + 1) * cfg.trajectory_step for k in range(cfg.num_trajectory_poses)]
    if traj_idx[-1] >= n:
        raise SampleError(
            f"log {current.log_name} has {n - 1 - current_index} frames after this one; the trajectory target "
            f"needs {cfg.future_frames_needed}",
            token=current.token,
        )
    future = np.stack([frames[i].pose for i in traj_idx])  # (N, 3) global
    trajectory = absolute_to_relative_se2(future, current.pose)  # (N, 3) local
    return SampleSpec(
        token=current.token,
        log_name=current.log_name,
        current_log_index=current_index,
        frame_log_indices=frame_log_indices,
        trajectory=trajectory,
        command=current.command,
    )
