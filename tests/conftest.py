"""Shared fixtures: a small synthetic NAVSIM-format dataset, written once per test session."""

from __future__ import annotations

import pytest

from _s3server import start_s3_server
from _trainer_cache import ensure_trained_checkpoint, ensure_trainer_cache
from wamcore.logs import reset_logging
from demoworld.dataset import DemoDataset, write_demo_dataset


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


@pytest.fixture(scope="session")
def trainer_cache(demo_dataset, tmp_path_factory):
    """(store path, train logs, held-out logs): every log of ``demo_dataset`` built once per session with the
    real build path (tiny teacher, feature size 64 as configs/demo.yaml expects). Treat it as read-only."""
    return ensure_trainer_cache(demo_dataset, tmp_path_factory.getbasetemp())


@pytest.fixture(scope="session")
def trained_run(trainer_cache, tmp_path_factory):
    """A run directory of configs/demo.yaml trained 2 steps (tests/_trainer_cache.FAST) on ``trainer_cache``
    with its held-out logs held out, made once per session, for the tests that only read a checkpoint."""
    return ensure_trained_checkpoint(trainer_cache, tmp_path_factory.getbasetemp())


@pytest.fixture(scope="module")
def s3():
    """A real S3-compatible server (moto) on 127.0.0.1 with the bucket "wam", one per test module."""
    server = start_s3_server()
    server.make_bucket("wam")
    yield server
    server.stop()


@pytest.fixture(autouse=True)
def _library_logging_as_without_a_cli():
    """A CLI run in-process (click's CliRunner) sets up the project's loggers (wamcore.logs); undo it after
    the test, so that the next test sees library records as a library user does (propagated to the root
    logger, where caplog captures them) whatever ran before it."""
    yield
    reset_logging()


# Every test's time (setup + call + teardown) of the last run, kept in pytest's cache
# (.pytest_cache/v/wam/durations): what the fast lane's `slow` markers are chosen from. Under pytest-xdist the
# controller receives every worker's reports and writes the file alone (a worker has `workerinput`).
_DURATIONS: dict[str, float] = {}


def pytest_runtest_logreport(report):
    _DURATIONS[report.nodeid] = _DURATIONS.get(report.nodeid, 0.0) + report.duration


def pytest_sessionfinish(session):
    is_worker = hasattr(session.config, "workerinput")
    if getattr(session.config, "cache", None) is not None and _DURATIONS and not is_worker:
        session.config.cache.set("wam/durations", dict(sorted(_DURATIONS.items())))
