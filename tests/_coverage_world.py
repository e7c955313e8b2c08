"""Caches of the synthetic world laid out like NAVSIM's navtrain sensor download: the images of frames that
are only future frames (offsets > 0) of the split's samples, and no sample's current or history frame, are
deleted before the build, so the build records those frames as ``no_images``.

The world is a hard-linked copy of the session's ``demo_dataset`` (deleting a link leaves the original
intact); which frames are future-only is taken from the build's own plan (``PlannedFrame.needs_images``).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import yaml

from pipeline.build import run_build
from pipeline.build_config import BuildConfig
from pipeline.build_plan import num_patches_for, plan_build
from pipeline.frame_pipeline import build_teacher_for
from pipeline.splits import SampleConfig

FEATURE_DIM = 64  # what configs/demo.yaml expects of the tiny teacher


def copy_world(demo_dataset, dst: Path) -> Path:
    """A hard-linked copy of the demo world's data root at ``dst`` (fast; files can be deleted from it)."""
    if not dst.exists():
        shutil.copytree(demo_dataset.root, dst, copy_function=os.link)
    return dst


def build_config(demo_dataset, root: Path, out: Path, *, frame_offsets: tuple[int, ...] | None = None,
                 num_history_frames: int = 4, num_future_frames: int = 10, frame_interval: int = 1) -> BuildConfig:
    """A fast build (tiny teacher, no workers) of every log of the world at ``root``; the scene filter's
    windows are ``num_history_frames + num_future_frames`` frames every ``frame_interval`` frames."""
    logs = sorted(demo_dataset.train_logs) + sorted(demo_dataset.test_logs)
    split_file = out.parent / f"{out.name}.split.yaml"
    split_file.write_text(yaml.safe_dump({
        "_target_": "navsim.common.dataclasses.SceneFilter", "num_history_frames": num_history_frames,
        "num_future_frames": num_future_frames, "frame_interval": frame_interval, "has_route": True,
        "max_scenes": None, "log_names": logs, "tokens": None,
    }))
    sample = SampleConfig() if frame_offsets is None else SampleConfig(frame_offsets=frame_offsets)
    return BuildConfig(out=str(out), split_file=str(split_file), data_split=demo_dataset.data_split,
                       data_root=str(root), teacher="tiny", teacher_options={"feature_dim": FEATURE_DIM},
                       workers=0, preprocess=demo_dataset.preprocess_config(), progress=False, sample=sample)


def delete_future_only_images(cfg: BuildConfig, break_frames: tuple[int, ...] = ()) -> list[str]:
    """Delete every camera image of the frames the build's plan marks as future-only; their tokens. Also
    delete the first used camera's image of the frames ``break_frames`` (indices into the store's frame
    order): a bad input frame the build stores invalid (``missing_image``)."""
    info = build_teacher_for(cfg).info.to_dict()
    plan = plan_build(cfg, info, num_patches=num_patches_for(info, cfg.preprocess.crop_hw))
    deleted = []
    for i, f in enumerate(plan.frames):
        if f.record is None:
            continue
        if i in break_frames:
            (plan.sensor_root / f.record.cameras[cfg.sample.cameras[0]].data_path).unlink(missing_ok=True)
        if f.needs_images:
            continue
        for cam in f.record.cameras.values():
            (plan.sensor_root / cam.data_path).unlink(missing_ok=True)
        deleted.append(f.token)
    return deleted


def build_without_future_images(demo_dataset, base: Path, name: str, *,
                                break_frames: tuple[int, ...] = (), **split) -> Path:
    """A finished cache ``base/<name>.zarr`` of a world whose future-only frames have no images (module doc),
    ``break_frames`` as in ``delete_future_only_images``; ``split`` goes to ``build_config``. Built once per
    ``base``/``name``."""
    out = base / f"{name}.zarr"
    if not (out / "manifest.json").exists():
        root = copy_world(demo_dataset, base / f"{name}_world")
        cfg = build_config(demo_dataset, root, out, **split)
        assert delete_future_only_images(cfg, break_frames), "the split has no future-only frames"
        run_build(cfg)
    return out
