"""A tiny cache of all logs of the session's synthetic world, built with the real build path (tiny teacher,
feature size 64 as configs/demo.yaml expects), shared by the trainer's test modules.

It is built once per test session under pytest's base temp directory; a second module calling
``ensure_trainer_cache`` finds the finished store (manifest present) and reuses it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import yaml

from pipeline.build import run_build
from pipeline.build_config import BuildConfig

FEATURE_DIM = 64

# The demo config shrunk to seconds: 4-sample global batches of 2-sample micro-batches, no workers.
FAST = [
    "train.global_batch_size=4",
    "train.micro_batch_size=2",
    "data.num_workers=0",
    "train.log_every=1",
    "train.checkpoint_every=1000",
]


def ensure_trainer_cache(demo_dataset, base: Path) -> tuple[Path, list[str], list[str]]:
    """(store path, train logs, held-out logs). The store holds every log of the demo world, so the
    trainer's own by-log validation split can hold the test logs out."""
    out = base / "trainer_cache.zarr"
    logs = sorted(demo_dataset.train_logs) + sorted(demo_dataset.test_logs)
    if not (out / "manifest.json").exists():
        split_file = base / "trainer_all_logs.yaml"
        split_file.write_text(yaml.safe_dump({
            "_target_": "navsim.common.dataclasses.SceneFilter", "num_history_frames": 4, "num_future_frames": 10,
            "frame_interval": 1, "has_route": True, "max_scenes": None, "log_names": logs, "tokens": None,
        }))
        run_build(BuildConfig(
            out=str(out), split_file=str(split_file), data_split=demo_dataset.data_split,
            data_root=str(demo_dataset.root), teacher="tiny", teacher_options={"feature_dim": FEATURE_DIM},
            workers=0, preprocess=demo_dataset.preprocess_config(), progress=False,
        ))
    return out, sorted(demo_dataset.train_logs), sorted(demo_dataset.test_logs)


def ensure_trained_checkpoint(cache: tuple[Path, list[str], list[str]], base: Path) -> Path:
    """A run directory of configs/demo.yaml trained 2 steps on ``ensure_trainer_cache``'s store with its
    held-out logs held out, made once per test session and shared by the modules that only read it (eval,
    predict, the vision check, the NAVSIM agent)."""
    from latentwam.checkpoint import list_checkpoints
    from latentwam.config import load_experiment
    from latentwam.train import run

    path, _, test_logs = cache
    out = base / "trained_demo_2steps"
    if [s for s, _ in list_checkpoints(out / "checkpoints")] == [2]:
        return out
    shutil.rmtree(out, ignore_errors=True)  # a run cut short by an earlier session's stop
    experiment = load_experiment(Path(__file__).resolve().parents[1] / "configs/demo.yaml",
                                 [*FAST, f"data.val_logs={json.dumps(test_logs)}", "train.max_steps=2"])
    run(experiment, path, out, progress=False)
    return out
