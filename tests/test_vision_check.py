"""How much a trained planner uses its cameras (`wam-train eval`'s vision check: grey crops, other samples'
crops) and the ego-status MLP baseline, on the session's tiny trainer cache and on synthetic arrays whose
target is a known function of the ego status."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import latentwam.dataset as dataset_module
from cache.reader import CacheReader
from latentwam import ego_baseline
from latentwam.cli import main as cli
from latentwam.evaluate import (GREY, constant_velocity_trajectory, evaluate, format_report, grey_images,
                                shuffled_crop_sources, swapped_images, trajectory_metrics, vision_reliance)

VARIANTS = ("images_grey", "images_shuffled")


def _eval_json(trained_run, path, *extra):
    res = CliRunner().invoke(cli, ["eval", "--checkpoint", str(trained_run), "--cache", str(path), "--device", "cpu",
                                   "--batch-size", "3", "--json", *extra])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


# ------------------------------------------------------------------------------------------ the derangement


@pytest.mark.parametrize("n,batch", [(2, 2), (7, 3), (9, 4), (16, 8), (17, 8), (5, 2)])
def test_crop_sources_have_no_fixed_point_and_stay_in_or_before_their_batch(n, batch):
    order, source = shuffled_crop_sources(n, batch)
    assert sorted(order.tolist()) == list(range(n))  # every sample read exactly once
    pos = np.arange(n)
    assert (source != pos).all()
    assert ((source >= 0) & (source < n)).all()
    first = (pos // batch) * batch
    in_batch = (source >= first) & (source < first + batch)
    # Only a last batch of one sample looks outside its batch: at the previous batch's first sample.
    outside = np.flatnonzero(~in_batch)
    if n % batch == 1:
        assert outside.tolist() == [n - 1] and source[n - 1] == n - 1 - batch
    else:
        assert outside.size == 0
        assert sorted(source.tolist()) == list(range(n))  # a permutation: every crop seen exactly once


def test_crop_sources_are_deterministic_and_seeded():
    a, b = shuffled_crop_sources(50, 8), shuffled_crop_sources(50, 8)
    assert (a[0] == b[0]).all() and (a[1] == b[1]).all()
    assert not (shuffled_crop_sources(50, 8, seed=1)[0] == a[0]).all()
    assert shuffled_crop_sources(1, 8)[1].size == 0  # one sample: no other sample's crops
    with pytest.raises(ValueError, match="at least 2"):
        shuffled_crop_sources(10, 1)


# -------------------------------------------------------------------------------- the batch transformations


def _batch(b=3, t=2):
    g = torch.Generator().manual_seed(0)
    return {"images": torch.randint(0, 256, (b, t, 2, 4, 6, 3), dtype=torch.uint8, generator=g),
            "ego_status": torch.arange(b * t * 8, dtype=torch.float32).reshape(b, t, 8),
            "command": torch.arange(b)}


def test_grey_batch_is_128_in_every_crop_of_every_frame_and_keeps_the_rest():
    batch = _batch()
    grey = grey_images(batch)
    assert grey["images"].dtype == torch.uint8 and grey["images"].shape == batch["images"].shape
    assert (grey["images"] == GREY).all() and GREY == 128
    assert grey["ego_status"] is batch["ego_status"] and grey["command"] is batch["command"]
    assert not (batch["images"] == 128).all()  # the input batch is not modified


def test_swapped_batch_gives_each_sample_the_named_samples_crops_and_its_own_status():
    batch = _batch()
    sw = swapped_images(batch, np.array([1, 2, 0]))
    for i, s in enumerate([1, 2, 0]):
        assert torch.equal(sw["images"][i], batch["images"][s])  # all frames, all cameras
    assert sw["ego_status"] is batch["ego_status"] and sw["command"] is batch["command"]
    single = {k: v[:1] for k, v in batch.items()}
    prev = batch["images"][2:3].clone()
    out = swapped_images(single, np.array([-1]), prev)
    assert torch.equal(out["images"][0], prev[0]) and not torch.equal(out["images"][0], single["images"][0])
    with pytest.raises(ValueError, match="previous"):
        swapped_images(single, np.array([-1]))


def _metrics(l2_4s):
    m = {k: 1.0 for k in ("l2_1s", "l2_2s", "l2_3s", "ade", "fde", "heading_error")}
    return {**m, "l2_4s": l2_4s, "num_samples": 5, "per_command": {}, "ego_status": None}


def test_report_says_in_words_how_much_worse_the_planner_gets_without_its_cameras():
    r = {"checkpoint": "c.pt", "step": 1, "cache": "x.zarr", "subset": "all samples", "num_samples": 5,
         "skipped_without_target": 0, "model": _metrics(1.0), "constant_velocity": _metrics(2.0),
         "images_grey": _metrics(1.5), "images_shuffled": _metrics(1.38), "ego_mlp": None,
         "vision_reliance": vision_reliance(1.0, 1.38)}
    assert r["vision_reliance"] == pytest.approx(1 - 1.0 / 1.38)
    text = format_report(r)
    assert ("without its cameras (crops of other samples) the planner's L2@4s is 38.0% worse "
            "(vision_reliance 0.28); with grey crops 50.0% worse") in text
    assert "not fitted (add --fit-ego-baseline TRAIN_CACHE)" in text
    r["images_shuffled"], r["vision_reliance"] = _metrics(0.8), vision_reliance(1.0, 0.8)
    assert "L2@4s is 20.0% better (vision_reliance -0.25)" in format_report(r)
    assert vision_reliance(1.0, 0.0) is None


# --------------------------------------------------------------------------------------- the eval command


@pytest.mark.slow
def test_eval_json_reports_the_vision_check_with_the_models_keys(trainer_cache, trained_run):
    path, _, _ = trainer_cache
    r = _eval_json(trained_run, path, "--subset", "val")
    for side in VARIANTS:
        assert set(r[side]) == set(r["model"]), side
        assert r[side]["num_samples"] == r["model"]["num_samples"] == r["num_samples"] > 0
        assert set(r[side]["per_command"]) == set(r["model"]["per_command"])
    assert {"l2_1s", "l2_4s", "ade", "fde", "num_samples"} <= set(r["constant_velocity"])
    assert r["vision_reliance"] == pytest.approx(1 - r["model"]["l2_4s"] / r["images_shuffled"]["l2_4s"])
    # Without --fit-ego-baseline the MLP is fitted on the checkpoint's own training cache (it is here).
    assert set(r["ego_mlp"]) == set(r["model"]) and r["ego_mlp_fit"]["cache"] == str(path)
    assert r["vision_check"] == {"seed": 0, "batch_size": 3}
    text = CliRunner().invoke(cli, ["eval", "--checkpoint", str(trained_run), "--cache", str(path), "--subset", "val",
                                    "--device", "cpu", "--batch-size", "3", "--no-ego-baseline"])  # same derangement
    assert text.exit_code == 0, text.output
    assert "without its cameras (crops of other samples) the planner's L2@4s is" in text.stdout
    assert f"(vision_reliance {r['vision_reliance']:.2f})" in text.stdout
    assert "--fit-ego-baseline TRAIN_CACHE" in text.stdout
    assert _eval_json(trained_run, path, "--subset", "val", "--no-ego-baseline", "--no-vision-check")["ego_mlp"] is None


@pytest.mark.slow
def test_the_vision_check_changes_the_planners_input_not_the_model_row(trainer_cache, trained_run):
    """Grey and shuffled crops really reach the planner (its L2 changes), while the model row, the baseline
    and the samples stay those of an evaluation without the check."""
    path, _, _ = trainer_cache
    on = _eval_json(trained_run, path)
    off = _eval_json(trained_run, path, "--no-vision-check")
    for key in ("images_grey", "images_shuffled", "vision_reliance", "vision_check"):
        assert key not in off
    assert off["num_samples"] == on["num_samples"]
    for side in ("model", "constant_velocity"):
        for key in ("l2_1s", "l2_4s", "ade", "fde", "heading_error"):
            assert on[side][key] == pytest.approx(off[side][key], rel=1e-4)  # only the read order differs
    assert on["images_grey"]["l2_4s"] != pytest.approx(on["model"]["l2_4s"], rel=1e-6)
    assert on["images_shuffled"]["l2_4s"] != pytest.approx(on["model"]["l2_4s"], rel=1e-6)


@pytest.mark.slow
def test_the_vision_check_is_the_same_through_loader_workers(trainer_cache, trained_run):
    """7 held-out samples in batches of 3: the last batch is one sample, which takes a kept copy of the
    previous batch's first crops; read by a worker into shared batch slots, the numbers are the same."""
    path, _, _ = trainer_cache
    main = _eval_json(trained_run, path, "--subset", "val")
    workers = _eval_json(trained_run, path, "--subset", "val", "--workers", "1")
    assert main["num_samples"] % 3 == 1  # the single-sample last batch is exercised
    for side in ("model", *VARIANTS):
        for key in ("l2_1s", "l2_4s", "ade", "heading_error"):
            assert workers[side][key] == pytest.approx(main[side][key], rel=1e-6), (side, key)


class CountingReader(CacheReader):
    """The real reader, counting the samples it reads with images."""

    samples_read: list[int] = []

    def get_batch(self, indices, out=None):
        if self.load_images:
            CountingReader.samples_read.extend(np.asarray(indices).tolist())
        return super().get_batch(indices, out=out)


@pytest.mark.slow
def test_the_vision_check_reads_each_sample_once(trainer_cache, trained_run, monkeypatch):
    path, _, _ = trainer_cache
    monkeypatch.setattr(dataset_module, "CacheReader", CountingReader)
    counts = {}
    for check in (True, False):
        CountingReader.samples_read = []
        r = evaluate(str(trained_run), str(path), batch_size=4, vision_check=check, ego_status=False)
        counts[check] = sorted(CountingReader.samples_read)
        assert len(counts[check]) == len(set(counts[check])) == r["num_samples"] + r["skipped_without_target"]
    assert counts[True] == counts[False]  # zero extra reads for the two variants


@pytest.mark.slow
def test_eval_with_the_ego_baseline_reports_ego_mlp(trainer_cache, trained_run):
    path, _, _ = trainer_cache
    r = _eval_json(trained_run, path, "--subset", "val", "--fit-ego-baseline", str(path), "--no-vision-check")
    assert set(r["ego_mlp"]) == set(r["model"]) and r["ego_mlp"]["num_samples"] == r["num_samples"]
    assert r["ego_mlp_fit"]["num_samples"] > r["num_samples"]  # fitted on every sample of the training cache
    # The same prediction recomputed here from the cache's arrays: fit on all, predict the val samples.
    model = ego_baseline.fit(*ego_baseline.training_arrays(path))
    from cache.index import read_samples_table

    logs = read_samples_table(path).log
    idx = [i for i, log in enumerate(logs) if log in trainer_cache[2]]
    b = CacheReader(path, images=False, features=False).get_batch(idx)
    status = b["ego_status"][np.arange(len(idx)), b["current_index"]]
    v = b["trajectory_valid"]
    expect = trajectory_metrics(ego_baseline.predict(model, status[v], b["command"][v]), b["trajectory"][v])
    assert r["ego_mlp"]["l2_4s"] == pytest.approx(expect["l2_4s"], rel=1e-5)
    text = CliRunner().invoke(cli, ["eval", "--checkpoint", str(trained_run), "--cache", str(path), "--device", "cpu",
                                    "--subset", "val", "--fit-ego-baseline", str(path), "--no-vision-check"])
    assert "ego-status MLP" in text.stdout and "fitted on this cache itself: optimistic" in text.stdout
    assert "without its cameras" not in text.stdout
    bad = CliRunner().invoke(cli, ["eval", "--checkpoint", str(trained_run), "--cache", str(path), "--device", "cpu",
                                   "--fit-ego-baseline", str(path.parent / "no_such.zarr")])
    assert bad.exit_code == 2 and "Traceback" not in bad.output


# ------------------------------------------------------------------------------- the ego MLP learns the curve


def _synthetic(n, seed):
    """Ego status with speed 0-15 m/s and a command; the target drives at that speed with a lateral offset
    growing as t^2 whose side and size depend on the command (left +, right -, forward/unknown 0)."""
    rng = np.random.default_rng(seed)
    status = np.zeros((n, 8), np.float32)
    cmd = rng.integers(0, 4, n)
    status[np.arange(n), cmd] = 1
    status[:, 4] = rng.uniform(0, 15, n)
    t = 0.5 * np.arange(1, 9)
    side = np.array([1.0, 0.0, -1.0, 0.0])[cmd]
    traj = np.zeros((n, 8, 3))
    traj[..., 0] = status[:, 4, None] * t
    traj[..., 1] = side[:, None] * (0.1 * status[:, 4, None]) * t ** 2
    traj[..., 2] = np.arctan2(2 * side[:, None] * 0.1 * status[:, 4, None] * t, status[:, 4, None] + 1e-3)
    return status, cmd, traj


def _l2_4s(model, status, cmd, traj):
    return trajectory_metrics(ego_baseline.predict(model, status, cmd), traj)["l2_4s"]


@pytest.mark.slow
def test_the_ego_mlp_learns_speed_and_command_far_better_than_constant_velocity():
    status, cmd, traj = _synthetic(1000, seed=0)
    test_status, test_cmd, test_traj = _synthetic(500, seed=1)
    cv = trajectory_metrics(constant_velocity_trajectory(test_status), test_traj)["l2_4s"]
    model = ego_baseline.fit(status, cmd, traj)
    assert _l2_4s(model, test_status, test_cmd, test_traj) < 0.25 * cv
    again = ego_baseline.fit(status, cmd, traj)  # deterministic
    for p, q in zip(model.net.parameters(), again.net.parameters()):
        assert torch.equal(p, q)


@pytest.mark.slow
def test_the_ego_mlp_claim_fails_when_its_input_is_zeroed():
    """Sabotage: without speed and command the same fit can only learn the mean trajectory, and the claim
    of the test above goes red."""
    status, cmd, traj = _synthetic(1000, seed=0)
    test_status, test_cmd, test_traj = _synthetic(500, seed=1)
    cv = trajectory_metrics(constant_velocity_trajectory(test_status), test_traj)["l2_4s"]
    blind = ego_baseline.fit(np.zeros_like(status), np.zeros_like(cmd), traj)
    assert not _l2_4s(blind, np.zeros_like(test_status), np.zeros_like(test_cmd), test_traj) < 0.25 * cv


def test_the_ego_mlp_refuses_no_samples_and_bad_shapes():
    with pytest.raises(ego_baseline.EgoBaselineError, match="no training samples"):
        ego_baseline.fit(np.zeros((0, 8)), np.zeros(0, np.int64), np.zeros((0, 8, 3)))
    with pytest.raises(ego_baseline.EgoBaselineError, match="targets must be"):
        ego_baseline.fit(np.zeros((3, 8)), np.zeros(3, np.int64), np.zeros((3, 8, 2)))
