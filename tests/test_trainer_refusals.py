"""What the trainer refuses or works around instead of going on quietly: config counts below 1 and floats
for integers are one error line naming the key; a latest checkpoint that cannot be read gives way to the
previous one, saying so; a cache from another teacher (same feature size) than the one a checkpoint was
trained on is refused by --resume, eval, predict and visualize, naming both teachers.

Everything runs through the real `wam-train` CLI (click's runner) on caches built with the real build path.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from _trainer_cache import FAST
from latentwam.checkpoint import list_checkpoints, load_checkpoint
from latentwam.cli import main as train_cli
from pipeline.cli import main as cache_cli

REPO = Path(__file__).resolve().parents[1]
DEMO = str(REPO / "configs/demo.yaml")


def _sets(*settings: str) -> list[str]:
    return [a for s in settings for a in ("--set", s)]


def _train(*args: str):
    return CliRunner().invoke(train_cli, list(map(str, args)), prog_name="wam-train")


def _one_error_line(result) -> str:
    assert result.exit_code == 2, (result.exit_code, result.stderr, result.exception)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("wam-train: error: "), result.stderr
    return lines[0]


@pytest.fixture(scope="module")
def trained(trainer_cache, tmp_path_factory):
    """A two-step run on the trainer cache with a checkpoint at each step."""
    path, _, test_logs = trainer_cache
    out = tmp_path_factory.mktemp("refusals") / "run"
    r = _train("run", "--config", DEMO, "--cache", path, "--out", out, "--quiet",
               *_sets(*FAST, f"data.val_logs={json.dumps(test_logs)}", "train.max_steps=2", "train.checkpoint_every=1",
                      "train.keep_checkpoints=0"))
    assert r.exit_code == 0, r.stderr
    assert [s for s, _ in list_checkpoints(out / "checkpoints")] == [1, 2]
    return out


# ---- config values ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("setting, message", [
    ("model.encoder.depth=0", "model.encoder.depth: must be >= 1, got 0"),
    ("model.encoder.num_heads=0", "model.encoder.num_heads: must be >= 1, got 0"),
    ("model.world_model.num_heads=0", "model.world_model.num_heads: must be >= 1, got 0"),
    ("model.world_model.num_layers=0", "model.world_model.num_layers: must be >= 1, got 0"),
    ("model.trajectory.num_layers=-1", "model.trajectory.num_layers: must be >= 1, got -1"),
    ("model.latent_dim=0", "model.latent_dim: must be >= 1, got 0"),
    ("train.micro_batch_size=0", "train.micro_batch_size: must be >= 1, got 0"),
    ("train.global_batch_size=0", "train.global_batch_size: must be >= 1, got 0"),
    ("train.max_steps=0", "train.max_steps: must be >= 1, got 0"),
    ("train.max_steps=1e1", "train.max_steps: expected an integer, got 10.0 (write 10)"),
    ("train.max_steps=2.5", "train.max_steps: expected an integer, got 2.5"),
    ("model.encoder.depth=2.0", "model.encoder.depth: expected an integer, got 2.0 (write 2)"),
])
def test_config_counts_and_integers_are_checked_naming_the_key(trainer_cache, tmp_path, setting, message):
    path, _, _ = trainer_cache
    out = tmp_path / "run"
    line = _one_error_line(_train("run", "--config", DEMO, "--cache", path, "--out", out, "--quiet",
                                  *_sets(*FAST, setting)))
    assert line.endswith(message), line
    assert not out.exists()


# ---- an unreadable latest checkpoint ------------------------------------------------------------------------


@pytest.mark.slow
def test_a_truncated_latest_checkpoint_gives_way_to_the_previous_one(trainer_cache, trained, tmp_path):
    path, _, test_logs = trainer_cache
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    first, latest = (p for _, p in list_checkpoints(run / "checkpoints"))
    latest.write_bytes(latest.read_bytes()[: latest.stat().st_size // 2])  # a copy cut short
    note = (f"wam-train: warning: the latest checkpoint {latest} cannot be read (")
    used = f"); using the previous one, {first}"

    r = _train("eval", "--checkpoint", run, "--cache", path, "--subset", "val", "--json", "--no-vision-check")
    assert r.exit_code == 0, r.stderr
    notes = [line for line in r.stderr.splitlines() if "cannot be read" in line]
    assert len(notes) == 1 and notes[0].startswith(note) and notes[0].endswith(used), r.stderr
    assert json.loads(r.stdout)["model"]["num_samples"] > 0

    # Named as a file, the same checkpoint is refused, never replaced by another one.
    line = _one_error_line(_train("eval", "--checkpoint", latest, "--cache", path, "--no-vision-check"))
    assert line.startswith(f"wam-train: error: {latest}: cannot read checkpoint: "), line

    # --resume continues from step 1 and writes step 2 again, whole.
    r = _train("run", "--resume", "--cache", path, "--out", run, "--quiet")
    assert r.exit_code == 0, r.stderr
    notes = [line for line in r.stderr.splitlines() if "cannot be read" in line]
    assert notes and all(n.startswith(note) and n.endswith(used) for n in notes), r.stderr
    assert "finished: 2/2 steps" in r.stderr
    assert load_checkpoint(latest)["step"] == 2


# ---- the teacher of a cache ---------------------------------------------------------------------------------


def _build_test_logs(demo_dataset, out: Path, *teacher_options: str) -> Path:
    w, h = demo_dataset.image_size
    opts = [a for o in ("feature_dim=64", *teacher_options) for a in ("--teacher-option", o)]
    r = CliRunner().invoke(cache_cli, [
        "build", "--split", demo_dataset.test_split, "--data-root", str(demo_dataset.root), "--devkit-root",
        str(demo_dataset.devkit_root), "--out", str(out), "--teacher", "tiny", *opts, "--workers", "0",
        "--source-size", f"{w}x{h}", "--device", "cpu"], prog_name="wam-cache")
    assert r.exit_code == 0, r.stderr
    return out


@pytest.mark.slow
def test_a_cache_from_another_teacher_of_the_same_feature_size_is_refused(trainer_cache, trained, demo_dataset,
                                                                          tmp_path):
    path, _, _ = trainer_cache
    same = _build_test_logs(demo_dataset, tmp_path / "same.zarr")
    other = _build_test_logs(demo_dataset, tmp_path / "seed1.zarr", "seed=1")
    r = _train("eval", "--checkpoint", trained, "--cache", same, "--no-vision-check")
    assert r.exit_code == 0, r.stderr  # the teacher the checkpoint was trained on: accepted
    teachers = "teacher of the training cache: model 'tiny (config.seed=0)', cache 'tiny (config.seed=1)'"
    for args in (["eval", "--checkpoint", trained, "--cache", other, "--no-vision-check"],
                 ["predict", "--checkpoint", trained, "--cache", other, "--out", tmp_path / "s.pkl"],
                 ["visualize", "--checkpoint", trained, "--cache", other, "--out", tmp_path / "a.png"]):
        line = _one_error_line(_train(*args))
        assert teachers in line and str(other) in line, line
    assert not (tmp_path / "s.pkl").exists() and not (tmp_path / "a.png").exists()
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    line = _one_error_line(_train("run", "--resume", "--cache", other, "--out", run, "--quiet"))
    assert teachers in line, line
    assert [s for s, _ in list_checkpoints(run / "checkpoints")] == [1, 2]  # nothing trained or written
