"""Checkpoints are shared between people: loading one (``run --resume``, ``eval``, ``predict``, ``visualize``)
must never run code from the file, and the refusal names the file."""

from __future__ import annotations

import logging
import os
import random
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from latentwam.checkpoint import CheckpointError, capture_rng_state, load_checkpoint, restore_rng_state


class _Payload:
    """What a crafted checkpoint carries: unpickling it calls ``open(marker, "w")``, i.e. runs code."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def _crafted(tmp_path: Path, marker: Path) -> Path:
    path = tmp_path / "checkpoints" / "step-00000001.pt"
    path.parent.mkdir()
    torch.save({"format_version": 1, "step": 1, "model": {}, "config": {}, "payload": _Payload(marker)}, path)
    return path


def test_a_crafted_checkpoint_runs_nothing_and_the_error_names_the_file(tmp_path):
    marker = tmp_path / "ran"
    path = _crafted(tmp_path, marker)
    # The file is a real attack: a plain unpickling runs the payload.
    torch.load(path, weights_only=False)
    assert marker.exists()
    marker.unlink()
    for given in (path, tmp_path):  # the file, or the run directory (its latest checkpoint)
        with pytest.raises(CheckpointError, match=str(path)):
            load_checkpoint(given)
        assert not marker.exists()


def test_rng_state_round_trips_through_a_weights_only_load(tmp_path):
    state = capture_rng_state()
    expected = (random.random(), float(np.random.rand()), float(torch.rand(1)))
    torch.save({"rng": state}, tmp_path / "s.pt")
    restore_rng_state(torch.load(tmp_path / "s.pt", weights_only=True)["rng"])
    assert (random.random(), float(np.random.rand()), float(torch.rand(1))) == expected


def test_a_checkpoint_written_before_the_rng_state_was_a_tensor_still_loads(tmp_path):
    """Older checkpoints hold numpy's RNG state as an array: numpy's array reconstruction is allowed (it builds
    data only), so they still resume exactly."""
    old_rng = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    expected = (random.random(), float(np.random.rand()), float(torch.rand(1)))
    path = tmp_path / "step-00000001.pt"
    torch.save({"format_version": 1, "step": 1, "model": {}, "config": {}, "rng": [old_rng]}, path)
    state = load_checkpoint(path)
    restore_rng_state(state["rng"][0])
    assert (random.random(), float(np.random.rand()), float(torch.rand(1))) == expected


class _Shell:
    """A crafted checkpoint's classic payload: ``os.system`` (pickled as ``posix.system``) via __reduce__."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {shlex.quote(str(self.marker))}",))


class _Opaque:
    """A plain class of some module: a checkpoint holding its instances needs the class imported to load."""


@pytest.mark.slow
def test_the_cli_refuses_a_crafted_checkpoint_in_one_line_naming_the_file_and_the_global(tmp_path):
    """torch refuses the file (nothing runs) with six lines advising the unsafe load; the user gets one line
    naming the file and what it refers to, and no advice to load it unsafely."""
    wam_train = str(Path(sys.executable).with_name("wam-train"))
    for payload, name in ((_Shell, "posix.system"), (_Payload, "builtins.open"),
                          (lambda _m: _Opaque(), f"{__name__}._Opaque")):
        marker = tmp_path / "ran"
        path = tmp_path / f"crafted-{name}.pt"
        torch.save({"format_version": 1, "step": 1, "model": {}, "config": {}, "payload": payload(marker)}, path)
        r = subprocess.run([wam_train, "eval", "--checkpoint", str(path), "--cache", str(tmp_path / "none.zarr"),
                            "--no-vision-check"], capture_output=True, text=True, timeout=300,
                           env={**os.environ, "OMP_NUM_THREADS": "1"})
        assert r.returncode == 2, (r.returncode, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"wam-train: error: {path}: "), r.stderr
        assert name in lines[0] and "other than tensors" in lines[0] and "run code" in lines[0], lines[0]
        assert "weights_only" not in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert not marker.exists()  # the payload did not run


def test_a_crafted_latest_checkpoint_gives_way_with_a_one_line_note_naming_the_global(tmp_path, caplog):
    marker = tmp_path / "ran"
    older = tmp_path / "checkpoints" / "step-00000001.pt"
    older.parent.mkdir()
    torch.save({"format_version": 1, "step": 1, "model": {}, "config": {}}, older)
    latest = older.with_name("step-00000002.pt")
    torch.save({"format_version": 1, "step": 2, "model": {}, "config": {}, "payload": _Shell(marker)}, latest)
    assert load_checkpoint(tmp_path / "checkpoints")["step"] == 1
    notes = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(notes) == 1 and str(latest) in notes[0] and "posix.system" in notes[0], notes
    assert "weights_only" not in notes[0] and not marker.exists()


def test_crafted_teacher_and_backbone_weights_are_refused_in_one_line_naming_the_global(tmp_path):
    """The other torch files a user hands over (--teacher-weights, DINOv2 weights): the same one line."""
    from torch import nn

    from pipeline.teachers.base import TeacherError
    from pipeline.teachers.checkpoint import load_prefixed_weights
    from wamcore.nn.dinov2_weights import DinoV2WeightsError, read_dinov2_checkpoint

    marker = tmp_path / "ran"
    path = tmp_path / "weights.pt"
    torch.save({"weight": torch.zeros(1, 1), "payload": _Shell(marker)}, path)
    for error, load in ((TeacherError, lambda: load_prefixed_weights("tiny", nn.Linear(1, 1), path, prefix="",
                                                                        skip_prefixes=())),
                        (DinoV2WeightsError, lambda: read_dinov2_checkpoint(path))):
        with pytest.raises(error) as info:
            load()
        text = str(info.value)
        assert str(path) in text and "posix.system" in text and "other than tensors" in text, text
        assert "\n" not in text and "weights_only" not in text, text
    assert not marker.exists()
