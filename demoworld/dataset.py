"""The demo dataset: ``write_demo_dataset`` writes the whole synthetic NAVSIM-format dataset (the logs through
``demoworld.log_writer``, NAVSIM's split files for a train and a held-out test split, ``demo_world.json``) and
returns a :class:`DemoDataset` saying where it is and what it holds, with the generator's ground truth per log.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import yaml

from cache.preprocess import PreprocessConfig
from navsim_io.logs import ALL_CAMERAS
from wamcore.scene_filter import SPLIT_CONFIG_DIR

from .errors import DemoDataError
from .events import event_parameters
from .log_writer import DATA_SPLIT, DemoLog, LogJob, write_logs
from .rig import RigCamera, navsim_like_rig

DEMO_FORMAT_VERSION = 2  # 2: the events world (stop gates, obstacles) and the "world" key
WORLDS = ("events", "cruise")  # events: the default; cruise: the first demo world (no events, speed waves)
TRAIN_SPLIT = "demo_train"
TEST_SPLIT = "demo_test"
DEVKIT_DIRNAME = "navsim_devkit"
# The demo split files' scene filter (NAVSIM's navtrain / navtest windows: 4 history frames incl. the current
# one, 10 future frames, a scene starting at every frame).
_NUM_HISTORY_FRAMES = 4
_NUM_FUTURE_FRAMES = 10
_SCENE_FRAME_INTERVAL = 1


@dataclass
class DemoDataset:
    """Where the demo dataset is and what it holds."""

    root: Path
    devkit_root: Path
    split_dir: Path  # <devkit>/navsim/planning/script/config/common/train_test_split
    data_split: str
    train_split: str
    test_split: str
    train_logs: list[str]
    test_logs: list[str]
    image_size: tuple[int, int]
    image_cameras: tuple[str, ...]
    rig: dict[str, RigCamera]
    logs: dict[str, DemoLog] = field(default_factory=dict)
    navtrain_style_images: bool = False  # train logs have images only for scenes' current and history frames

    @property
    def num_images(self) -> int:
        """Image files written (frames with images x image cameras, over all logs)."""
        return sum(len(log.image_frames) for log in self.logs.values()) * len(self.image_cameras)

    @property
    def logs_dir(self) -> Path:
        return self.root / "navsim_logs" / self.data_split

    @property
    def sensor_root(self) -> Path:
        return self.root / "sensor_blobs" / self.data_split

    def preprocess_config(self, **overrides) -> PreprocessConfig:
        """The paper's resize + crop for this dataset's images (``image_size`` is (W, H))."""
        w, h = self.image_size
        return PreprocessConfig(source_hw=(h, w), **overrides)


def _split_yaml(scene_filter_name: str, data_split: str) -> str:
    body = {"defaults": [{"scene_filter": scene_filter_name}], "data_split": data_split}
    return yaml.safe_dump(body, sort_keys=False)


def _scene_filter_yaml(log_names: list[str]) -> str:
    body = {
        "_target_": "navsim.common.dataclasses.SceneFilter",
        "_convert_": "all",
        "num_history_frames": _NUM_HISTORY_FRAMES,
        "num_future_frames": _NUM_FUTURE_FRAMES,
        "frame_interval": _SCENE_FRAME_INTERVAL,
        "has_route": True,
        "max_scenes": None,
        "log_names": list(log_names),
        "tokens": None,
    }
    return yaml.safe_dump(body, sort_keys=False)


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def navtrain_style_frames(num_frames: int) -> tuple[int, ...]:
    """The frames of a demo log that are the current or a history frame of some scene of the demo split files
    (every frame has a route, so every full window is a scene): those NAVSIM's navtrain download has images of."""
    window = _NUM_HISTORY_FRAMES + _NUM_FUTURE_FRAMES
    starts = range(0, num_frames - window + 1, _SCENE_FRAME_INTERVAL)
    return tuple(sorted({s + k for s in starts for k in range(_NUM_HISTORY_FRAMES)}))


def log_names_for(num_logs: int, seed: int) -> list[str]:
    return [f"demo-{seed:04d}_log{i:03d}" for i in range(num_logs)]


def write_demo_dataset(
    out: str | Path,
    *,
    num_logs: int = 4,
    frames_per_log: int = 40,
    seed: int = 0,
    image_size: tuple[int, int] = (1920, 1080),
    image_cameras: Sequence[str] | None = None,
    jpeg_quality: int = 90,
    workers: int = 1,
    progress: bool = False,
    navtrain_style_images: bool = False,
    world: str = "events",
) -> DemoDataset:
    """Write the synthetic NAVSIM-format dataset to ``out`` and return what it holds (with ground truth).

    ``image_cameras`` limits which cameras get image files (default: all 8; the pickles always carry all
    8 calibrations). ``workers`` > 1 writes logs in parallel processes; the output does not depend on it.
    ``navtrain_style_images`` writes the train logs' images only for the current and history frames of their
    scenes (:func:`navtrain_style_frames`), as NAVSIM's navtrain sensor download holds them.
    ``world`` is ``"events"`` (stop gates and obstacles that only the cameras show; see ``demoworld.events``) or
    ``"cruise"`` (the first demo world: no events, the speed varies in slow waves).
    Refuses to write into a non-empty folder that is not a demo dataset, or one written with the other
    ``navtrain_style_images`` (its images would be left there).
    """
    out = Path(out)
    cameras = _check_demo_arguments(out, num_logs, frames_per_log, image_size, image_cameras, world)
    _check_image_style(out, navtrain_style_images)
    w, h = image_size
    names = log_names_for(num_logs, seed)
    num_test = max(1, round(num_logs / 4))
    roles = ["train"] * (num_logs - num_test) + ["test"] * num_test
    params = _world_params(seed, frames_per_log, (w, h), cameras, jpeg_quality, names, roles, world)
    if navtrain_style_images:  # only then: a world with every image keeps its demo_world.json bytes
        params["navtrain_style_images"] = True
    marker = out / "demo_world.json"
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write_text(marker, json.dumps({**params, "complete": False}, indent=2))
    (out / "navsim_logs" / DATA_SPLIT).mkdir(parents=True, exist_ok=True)
    (out / "sensor_blobs" / DATA_SPLIT).mkdir(parents=True, exist_ok=True)

    jobs = _log_jobs(out, names, roles, seed, frames_per_log, (w, h), cameras, jpeg_quality, world,
                     navtrain_style_images)
    logs = write_logs(jobs, workers, len(cameras), progress)

    devkit = out / DEVKIT_DIRNAME
    split_dir = _write_split_files(devkit, params)
    _atomic_write_text(marker, json.dumps({**params, "complete": True}, indent=2))
    return DemoDataset(root=out, devkit_root=devkit, split_dir=split_dir, data_split=DATA_SPLIT,
                       train_split=TRAIN_SPLIT,
                       test_split=TEST_SPLIT, train_logs=params["train_logs"], test_logs=params["test_logs"],
                       image_size=(w, h), image_cameras=cameras, rig=navsim_like_rig((w, h)), logs=logs,
                       navtrain_style_images=navtrain_style_images)


def _write_split_files(devkit: Path, params: dict) -> Path:
    """The train and test split files and their scene filters in NAVSIM's layout under ``devkit``; returns their
    folder."""
    split_dir = devkit / SPLIT_CONFIG_DIR
    for split, role in ((TRAIN_SPLIT, "train"), (TEST_SPLIT, "test")):
        _atomic_write_text(split_dir / f"{split}.yaml", _split_yaml(split, DATA_SPLIT))
        _atomic_write_text(split_dir / "scene_filter" / f"{split}.yaml", _scene_filter_yaml(params[f"{role}_logs"]))
    return split_dir


def _log_jobs(out: Path, names: list[str], roles: list[str], seed: int, frames_per_log: int,
              image_size: tuple[int, int], cameras: tuple[str, ...], jpeg_quality: int, world: str,
              navtrain_style_images: bool) -> list[LogJob]:
    """One ``write_log`` job per log, each with its random stream spawned from ``seed``."""
    seeds = np.random.SeedSequence(seed).spawn(len(names))
    navtrain_frames = navtrain_style_frames(frames_per_log)
    every_frame = tuple(range(frames_per_log))
    return [LogJob(out=str(out), log_name=name, role=role, log_index=i, seed_seq=seeds[i], num_frames=frames_per_log,
                   image_size=image_size, image_cameras=cameras, jpeg_quality=jpeg_quality, world_kind=world,
                   image_frames=navtrain_frames if navtrain_style_images and role == "train" else every_frame)
            for i, (name, role) in enumerate(zip(names, roles))]


def _world_params(seed: int, frames_per_log: int, image_size: tuple[int, int], cameras: tuple[str, ...],
                  jpeg_quality: int, names: list[str], roles: list[str], world: str) -> dict:
    """The generator's parameters and the split assignment, as ``demo_world.json`` records them."""
    w, h = image_size
    events = {"events": event_parameters()} if world == "events" else {}
    return {
        "format_version": DEMO_FORMAT_VERSION, "world": world, **events, "seed": seed, "num_logs": len(names),
        "frames_per_log": frames_per_log,
        "image_size": [w, h], "image_cameras": list(cameras), "jpeg_quality": jpeg_quality,
        "data_split": DATA_SPLIT, "train_split": TRAIN_SPLIT, "test_split": TEST_SPLIT,
        "train_logs": [n for n, r in zip(names, roles) if r == "train"],
        "test_logs": [n for n, r in zip(names, roles) if r == "test"],
    }


def _check_demo_arguments(out: Path, num_logs: int, frames_per_log: int, image_size: tuple[int, int],
                          image_cameras: Sequence[str] | None, world: str) -> tuple[str, ...]:
    """DemoDataError for arguments no demo dataset can be written with; returns the cameras to render."""
    if world not in WORLDS:
        raise DemoDataError(f"unknown world {world!r}; choose one of {list(WORLDS)}")
    if num_logs < 2:
        raise DemoDataError(f"num_logs must be >= 2 (one train and one held-out test log), got {num_logs}")
    if frames_per_log < 14:
        raise DemoDataError(f"frames_per_log must be >= 14 (a NAVSIM scene is 4 + 10 frames), got {frames_per_log}")
    w, h = image_size
    if w < 16 or h < 16:
        raise DemoDataError(f"image_size must be at least 16x16, got {image_size}")
    cameras = tuple(ALL_CAMERAS if image_cameras is None else image_cameras)
    unknown = [c for c in cameras if c not in ALL_CAMERAS]
    if unknown:
        raise DemoDataError(f"unknown camera(s) {unknown}; known: {list(ALL_CAMERAS)}")
    if out.exists() and any(out.iterdir()) and not (out / "demo_world.json").is_file():
        raise DemoDataError("output folder is not empty and holds no demo dataset; choose a new folder", path=out)
    return cameras


def _check_image_style(out: Path, navtrain_style_images: bool) -> None:
    """DemoDataError when ``out`` holds a demo world written with the other ``navtrain_style_images``."""
    marker = out / "demo_world.json"
    if not marker.is_file():
        return
    try:
        existing = bool(json.loads(marker.read_text()).get("navtrain_style_images", False))
    except (OSError, ValueError, AttributeError) as exc:
        raise DemoDataError(f"cannot read the existing demo_world.json ({exc}); choose a new folder",
                            path=marker) from exc
    if existing != navtrain_style_images:
        have = "navtrain-style" if existing else "all"
        raise DemoDataError(f"the folder holds a demo world with {have} images; write the other kind to a new folder",
                            path=out)
