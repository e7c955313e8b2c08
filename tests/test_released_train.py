"""The released variant (configs/released.yaml, the public Latent-WAM release's architecture and recipe) trains
on our caches with our trainer: a short CPU run on the session's tiny demo cache gives finite values of every
loss term, and a paused run resumes to the uninterrupted run's weights bit for bit."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2

import pytest
import torch
from click.testing import CliRunner

from _trainer_cache import FAST
from cache.reader import CacheReader
from latentwam.checkpoint import load_checkpoint, load_trained_model
from latentwam.cli import main as cli
from latentwam.config import load_experiment
from latentwam.evaluate import evaluate
from latentwam.model import ReleasedLatentWAM
from latentwam.submission import pickle_globals
from latentwam.train import run
from latentwam.visualize import render_attention

REPO = Path(__file__).resolve().parents[1]

# configs/released.yaml at the demo cache's sizes (teacher features of 64 channels) and a tiny backbone: every
# architecture and recipe choice of the release is kept, only widths and depths shrink.
TINY_RELEASED = [
    "model.latent_dim=64", "model.encoder.backbone=vits14", "model.encoder.depth=2", "model.encoder.embed_dim=64",
    "model.encoder.num_heads=2", "model.encoder.mlp_ratio=2.0", "model.encoder.num_scene_queries=4",
    "model.geometry.teacher_feature_dim=64", "model.world_model.num_layers=2", "model.world_model.num_heads=2",
    "model.world_model.ffn_dim=128", "model.trajectory.num_layers=2", "model.trajectory.num_heads=2",
    "model.trajectory.ffn_dim=128", "model.released.projector_hidden_dim=64",
    "model.released.geometry_hidden_dim=64", "model.released.head_hidden_dim=64",
    "model.released.ego_head_hidden_dim=64", "train.precision=fp32",
]


def _experiment(test_logs, *extra):
    # Steps of 2 samples, accumulated over 2 micro-batches of 1 as FAST's 4 over 2 of 2: half the work.
    return load_experiment(REPO / "configs/released.yaml",
                           [*TINY_RELEASED, *FAST, "train.global_batch_size=2", "train.micro_batch_size=1",
                            f"data.val_logs={json.dumps(test_logs)}", "train.max_steps=3", *extra])


@pytest.mark.slow
def test_the_released_variant_trains_with_its_recipe_and_resumes_bit_identically(trainer_cache, tmp_path):
    path, _, test_logs = trainer_cache
    whole = run(_experiment(test_logs), path, tmp_path / "whole", progress=False)
    assert whole.finished and whole.step == 3
    rows = [json.loads(line) for line in (tmp_path / "whole" / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in rows if "loss" in r]
    assert [r["step"] for r in steps] == [1, 2, 3]
    for r in steps:  # every term of the release's objective, finite, on every step
        for term in ("loss", "loss/traj", "loss/align", "loss/wm", "loss/ego"):
            assert math.isfinite(r[term]), (term, r)
    # The release's schedule: warm-up from 0.01 x lr (max(1, int(0.1 x 3)) = 1 step), then cosine.
    assert steps[0]["lr"] == pytest.approx(2e-4 * 0.01)
    assert math.isfinite(whole.val["val/l2_4s"])

    part = run(_experiment(test_logs, "train.pause_after_step=1"), path, tmp_path / "part", progress=False)
    assert not part.finished and part.step == 1
    resumed = run(_experiment(test_logs), path, tmp_path / "part", resume=True, progress=False)
    assert resumed.finished and resumed.step == 3
    a, b = load_checkpoint(whole.checkpoint), load_checkpoint(resumed.checkpoint)
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k

    # What every command loads: the checkpoint's recorded config builds the released variant again.
    # eval's ego-status path runs the released variant's training forward (its status-token decoders).
    report = evaluate(str(whole.checkpoint), str(path), batch_size=4, vision_check=False, fit_ego_baseline=False)
    ego = report["model"]["ego_status"]
    assert ego is not None and math.isfinite(report["model"]["l2_4s"]), report["model"]
    # The submission export and the attention-map pictures run from it too.
    sub = tmp_path / "submission.pkl"
    r = CliRunner().invoke(cli, ["predict", "--checkpoint", str(tmp_path / "whole"), "--cache", str(path), "--out",
                                 str(sub), "--batch-size", "4"], prog_name="wam-train")
    assert r.exit_code == 0, r.output
    data = sub.read_bytes()
    assert ("navsim.common.dataclasses", "Trajectory") in pickle_globals(data)
    assert all(t.encode() in data for t in CacheReader(path).tokens)  # a trajectory for every token
    png = render_attention(whole.checkpoint, path, tmp_path / "attention.png", samples=[0, 1], num_layers=2)
    picture = cv2.imread(str(png))
    assert picture is not None and picture.shape[0] > 224 and picture.std() > 0
    model, experiment, _ = load_trained_model(whole.checkpoint)
    assert isinstance(model, ReleasedLatentWAM) and experiment.model.variant == "released"
    assert experiment.loss.traj_mode_selection == "winner_take_all" and experiment.loss.align_cosine_axis == "time"
