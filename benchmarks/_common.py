"""Shared by the benchmarks: the machine description for docs/benchmarks.md and the synthetic demo cache."""

from __future__ import annotations

import importlib.metadata
import os
import platform
from pathlib import Path

from cache.sample import CAMERAS


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def describe_machine(packages: tuple[str, ...] = ()) -> str:
    """CPUs and model, RAM, GPU, load at the start, Python, torch (+ threads) and the named packages' versions."""
    import torch

    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    gpu = f"GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else "no GPU"
    versions = "".join(f", {p} {importlib.metadata.version(p)}" for p in packages)
    return (f"{os.cpu_count()} CPUs ({cpu_model()}), {mem:.0f} GiB RAM, {gpu}, load average {os.getloadavg()[0]:.1f} "
            f"at the start; Python {platform.python_version()}, torch {torch.__version__} "
            f"({torch.get_num_threads()} threads){versions}")


def parse_image_size(parser, text: str) -> tuple[int, int]:
    """``WxH`` (e.g. 1920x1080) as (width, height); an argparse error naming --image-size otherwise."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        parser.error(f"--image-size must be WxH, got {text!r}")
    return w, h


def build_demo_cache(work: Path, logs: int, frames_per_log: int, feature_dim: int,
                     image_size: tuple[int, int] = (1920, 1080), image_codec: str = "none",
                     feature_dtype: str = "float16", world_workers: int = 2) -> Path:
    """The synthetic world (L0/F0/R0 images only, its logs rendered by ``world_workers`` processes) built into
    ``work/cache.zarr`` by the real build path, with every log in one split, using the tiny teacher at
    ``feature_dim``."""
    import yaml

    from pipeline.build import run_build
    from pipeline.build_config import BuildConfig
    from pipeline.demo_world import write_demo_dataset

    ds = write_demo_dataset(work / "data", num_logs=logs, frames_per_log=frames_per_log, seed=0, image_size=image_size,
                            image_cameras=CAMERAS, workers=world_workers)
    split = work / "all_logs.yaml"
    split.write_text(yaml.safe_dump({"num_history_frames": 4, "num_future_frames": 10, "frame_interval": 1,
                                     "has_route": True, "log_names": ds.train_logs + ds.test_logs}))
    out = work / "cache.zarr"
    run_build(BuildConfig(out=str(out), split_file=str(split), data_split=ds.data_split, data_root=str(ds.root),
                          teacher="tiny", teacher_options={"feature_dim": feature_dim}, workers=1,
                          image_codec=image_codec, feature_dtype=feature_dtype,
                          preprocess=ds.preprocess_config(), progress=False), log=lambda s: None)
    return out


def evict(path: Path) -> None:
    """Drop a store's files (or one file) from the page cache: clean pages only, no root needed."""
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
    for p in files:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)
