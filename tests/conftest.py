"""Shared fixtures: a small synthetic NAVSIM-format dataset, written once per test session."""

from __future__ import annotations

import pytest

from pipeline.demo_world import DemoDataset, write_demo_dataset


@pytest.fixture(scope="session")
def demo_dataset(tmp_path_factory) -> DemoDataset:
    """3 logs x 20 frames (2 train logs, 1 held-out test log), all 8 cameras at 480x270.

    Attributes: ``.root`` (the OPENSCENE_DATA_ROOT), ``.devkit_root`` (the NAVSIM_DEVKIT_ROOT),
    ``.split_dir``, ``.data_split`` ("demo"), ``.train_split`` / ``.test_split`` ("demo_train" /
    "demo_test"), ``.train_logs`` / ``.test_logs``, ``.logs_dir``, ``.sensor_root``, ``.image_size``,
    ``.rig`` (calibration per camera), ``.logs`` (the generator's ground truth per log) and
    ``.preprocess_config()`` (the paper's resize + crop for this image size). Treat it as read-only.
    """
    root = tmp_path_factory.mktemp("demo_world") / "data"
    return write_demo_dataset(root, num_logs=3, frames_per_log=20, seed=7, image_size=(480, 270))


@pytest.fixture
def demo_env(demo_dataset, monkeypatch) -> DemoDataset:
    """``demo_dataset`` with $OPENSCENE_DATA_ROOT and $NAVSIM_DEVKIT_ROOT pointing at it."""
    monkeypatch.setenv("OPENSCENE_DATA_ROOT", str(demo_dataset.root))
    monkeypatch.setenv("NAVSIM_DEVKIT_ROOT", str(demo_dataset.devkit_root))
    return demo_dataset
