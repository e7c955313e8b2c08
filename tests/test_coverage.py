"""Coverage of a cache's samples: which frames have images and features (per offset) and which loss terms
the samples get. Computed from the small arrays; must equal what the trainer's loss masks give on the same
cache, and is shown by `wam-cache inspect`, the build's report and last lines, and the trainer's start."""

from __future__ import annotations

import logging
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from _coverage_world import build_without_future_images
from _trainer_cache import FAST, ensure_trainer_cache
from cache import schema
from cache.coverage import (frame_offset_coverage, read_coverage_arrays, supervision_coverage,
                            supervision_units)
from cache.reader import CacheReader
from latentwam.cli import main as train_main
from latentwam.config import load_experiment
from latentwam.losses import loss_masks
from latentwam.model import build_model
from latentwam.train import run
from pipeline.cli import main as cache_main

REPO = Path(__file__).resolve().parents[1]
COMMAND = "wam-cache needed-images --split navtrain --missing-only"

# Frames 0 (only a -3 history frame) and 3 (the current frame of the first sample) of the first log lose
# a camera image: some samples lose their -3 frame, one its current frame.
BROKEN = (0, 3)


@pytest.fixture(scope="module")
def navtrain_like(demo_dataset, tmp_path_factory):
    """(cache, build log lines): every log, a sample at every frame 3..9 of each 20-frame log at offsets
    -3/0/+4/+8; the future-only frames (10..17) have no images, and two needed frames miss a camera."""
    lines: list[str] = []
    collect = logging.Handler()
    collect.emit = lambda record: lines.append(record.getMessage())  # type: ignore[method-assign]
    logger = logging.getLogger("pipeline")
    level = logger.level
    logger.addHandler(collect)
    logger.setLevel(logging.INFO)
    try:
        out = build_without_future_images(demo_dataset, tmp_path_factory.mktemp("coverage"), "navtrain_like",
                                          break_frames=BROKEN)
    finally:
        logger.removeHandler(collect)
        logger.setLevel(level)
    return out, lines


def _masks_over_cache(path: Path, overrides: list[str]) -> dict[str, np.ndarray]:
    """Per sample and unit, the trainer's loss masks from the real model's outputs on every batch."""
    experiment = load_experiment(REPO / "configs/demo.yaml", overrides)
    torch.manual_seed(0)
    model = build_model(experiment.model).eval()
    reader = CacheReader(path)
    got: dict[str, list[np.ndarray]] = {"traj": [], "align": [], "wm": [], "ego": []}
    for start in range(0, len(reader), 8):
        batch = {k: torch.from_numpy(np.ascontiguousarray(v))
                 for k, v in reader.get_batch(np.arange(start, min(start + 8, len(reader)))).items()}
        with torch.no_grad():
            masks = loss_masks(model(batch), batch, experiment.loss)
        for k in got:
            m = getattr(masks, k)
            if m is not None:
                got[k].append(m.numpy())
    return {k: np.concatenate(v) for k, v in got.items() if v}


@pytest.mark.slow
@pytest.mark.parametrize("overrides,world_model,keep", [
    ([], True, False),
    (["loss.traj_missing_camera=keep"], True, True),
    (["model.world_model.enabled=false", "model.ego.supervision=false"], False, False),
])
def test_coverage_equals_the_loss_masks_over_all_batches(navtrain_like, overrides, world_model, keep):
    path, _ = navtrain_like
    arrays = read_coverage_arrays(path)
    policy = "keep" if keep else "drop"
    units = supervision_units(arrays, world_model=world_model, traj_missing_camera=policy)
    masks = _masks_over_cache(path, overrides)
    assert set(masks) == ({"traj", "align", "wm", "ego"} if world_model else {"traj", "align"})
    for term, mask in masks.items():
        np.testing.assert_array_equal(units[term], mask, err_msg=term)
    cov = supervision_coverage(arrays, world_model=world_model, traj_missing_camera=policy)
    for term, mask in masks.items():
        per_sample = mask if mask.ndim == 1 else mask.any(axis=1)
        assert cov[term] == pytest.approx(per_sample.mean()), term
    # The broken current frame drops its sample from L_traj only under "drop".
    assert cov["traj"] == pytest.approx(1.0 if keep else 20 / 21)
    assert not units["align"].all() and not units["wm"].all()


def test_frame_offset_coverage_counts_images_and_features_per_offset(navtrain_like):
    path, _ = navtrain_like
    cov = frame_offset_coverage(read_coverage_arrays(path))
    assert list(cov) == ["-3", "0", "4", "8"]
    assert all(c["exists"] == 1.0 for c in cov.values())
    # 21 samples (7 per log): frame 0 is the -3 frame of one sample, frame 3 the current frame of that
    # sample and the -3 frame of another; +4 lands on frames 7..13, of which 7..9 are some sample's current
    # frame; +8 only on future-only frames.
    assert cov["-3"]["images"] == pytest.approx(19 / 21)
    assert cov["0"]["images"] == pytest.approx(20 / 21)
    assert cov["4"]["images"] == pytest.approx(9 / 21)
    assert cov["8"] == {"exists": 1.0, "images": 0.0, "features": 0.0}
    assert all(c["features"] <= c["images"] for c in cov.values())


def test_inspect_prints_and_returns_the_coverage(navtrain_like):
    path, _ = navtrain_like
    arrays = read_coverage_arrays(path)
    r = CliRunner().invoke(cache_main, ["inspect", str(path), "--json"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["frame_offset_coverage"] == frame_offset_coverage(arrays)  # JSON floats round-trip exactly
    assert d["supervision_coverage"] == supervision_coverage(arrays)
    assert d["frame_offset_coverage"]["8"]["images"] == 0.0
    r = CliRunner().invoke(cache_main, ["inspect", str(path)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    table = [line.split() for line in r.stdout.splitlines()]
    assert ["+8", "100.0%", "0.0%", "0.0%"] in table
    assert ["+4", "100.0%", f"{9 / 21:.1%}", f"{9 / 21:.1%}"] in table
    assert any(line.startswith("  samples that get each loss term") and "L_traj 95.2%" in line
               for line in r.stdout.splitlines())


def test_build_warns_about_future_frames_without_images(navtrain_like, demo_dataset, tmp_path_factory):
    path, lines = navtrain_like
    report = json.loads((path / schema.BUILD_REPORT).read_text())
    assert report["frame_offset_coverage"]["8"]["images"] == 0.0
    assert set(report["supervision_coverage"]) == {"traj", "align", "wm", "ego"}
    (warning,) = report["warnings"]
    assert "+4: 57%" in warning and "+8: 100%" in warning
    assert "L_wm" in warning and "L_align" in warning and COMMAND in warning
    assert "navtrain sensor download ships only current and history frames" in warning
    last = lines[-1].splitlines()  # the build's summary, logged last
    assert last[-1] == f"  WARNING: {warning}"
    # A world with every image: no warning.
    full, _, _ = ensure_trainer_cache(demo_dataset, tmp_path_factory.getbasetemp())
    full_report = json.loads((full / schema.BUILD_REPORT).read_text())
    assert full_report["warnings"] == []
    assert all(c["images"] == 1.0 for c in full_report["frame_offset_coverage"].values())


@pytest.fixture(scope="module")
def no_future_images(demo_dataset, tmp_path_factory):
    """A cache at offsets 0/+4/+8 with samples at frames 0 and 9 of each log: no sample's +4/+8 frame is
    another's current frame, so with the future-only images deleted no prediction has a target image."""
    return build_without_future_images(demo_dataset, tmp_path_factory.mktemp("coverage_nofuture"), "no_future",
                                       frame_offsets=(0, 4, 8), num_history_frames=1, num_future_frames=8,
                                       frame_interval=9)


TRAIN_ARGS = ["--config", str(REPO / "configs/demo.yaml"), *[a for s in FAST for a in ("--set", s)],
              "--set", "model.world_model.frame_offsets=[0,4,8]", "--set", "train.max_steps=2"]


@pytest.mark.slow
def test_trainer_refuses_a_weighted_term_without_coverage(no_future_images, tmp_path):
    cov = supervision_coverage(read_coverage_arrays(no_future_images))
    assert cov["wm"] == 0.0 and cov["traj"] == 1.0
    # The current frame is aligned (and has images), so L_align keeps samples: only L_wm is refused.
    assert cov["align"] == 1.0
    r = CliRunner().invoke(train_main, ["run", "--cache", str(no_future_images), "--out", str(tmp_path / "run"),
                                        *TRAIN_ARGS])
    assert r.exit_code != 0
    assert "L_wm (loss.wm_weight = 0.2)" in r.output and "L_align" not in r.output.split("no training sample")[1]
    assert "train.allow_missing_supervision=true" in r.output and "loss.wm_weight to 0" in r.output
    assert "L_wm 0.0%" in r.output  # the start report, printed before the refusal
    assert not (tmp_path / "run" / "metrics.jsonl").exists()


@pytest.mark.slow
def test_trainer_trains_without_coverage_when_allowed(no_future_images, tmp_path):
    experiment = load_experiment(REPO / "configs/demo.yaml", [*FAST, "model.world_model.frame_offsets=[0,4,8]",
                                                            "train.max_steps=2",
                                                            "train.allow_missing_supervision=true"])
    result = run(experiment, no_future_images, tmp_path / "run", progress=False)
    assert result.finished and result.step == 2
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in rows if "event" not in r]
    assert steps and all(r["valid_frac_wm"] == 0.0 and r["valid_frac_traj"] == 1.0 for r in steps)
    # With the weight set to 0 the run starts without the flag.
    zero = load_experiment(REPO / "configs/demo.yaml", [*FAST, "model.world_model.frame_offsets=[0,4,8]",
                                                      "train.max_steps=1", "loss.wm_weight=0"])
    assert run(zero, no_future_images, tmp_path / "zero", progress=False).finished
