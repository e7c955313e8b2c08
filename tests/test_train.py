"""The trainer end to end on a tiny cache built with the real build path: LR schedule, batch arithmetic,
bit-exact resume, two gloo ranks under torchrun, and the eval / predict / visualize / plot commands."""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from _trainer_cache import FAST
from cache.reader import CacheReader
from latentwam.checkpoint import list_checkpoints, load_checkpoint, save_checkpoint
from latentwam.cli import main as cli
from latentwam.cache_fit import CacheMismatchError
from latentwam.config import TrainConfig, load_experiment
from latentwam.evaluate import constant_velocity_trajectory, evaluate, trajectory_metrics
from latentwam.submission import pickle_globals
from latentwam.train import lr_at, run
from wamcore import faults
from wamcore.config import ConfigError

REPO = Path(__file__).resolve().parents[1]


def _experiment(test_logs, *extra):
    # Hold the test log out by name, as NAVSIM holds its val_logs out of navtrain.
    return load_experiment(REPO / "configs/demo.yaml",
                           [*FAST, f"data.val_logs={json.dumps(test_logs)}", "train.max_steps=4", *extra])


class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.records: list[logging.LogRecord] = []

    def emit(self, record):
        self.records.append(record)


@pytest.fixture(scope="module")
def whole_run(trainer_cache, tmp_path_factory):
    """(run directory, RunResult, warnings it logged) of ``_experiment`` trained uninterrupted (4 steps, the
    held-out log validated at the end), made once for the tests of this module that compare with it or read
    its validation: the resume, the loader workers, eval's metrics. Treat it as read-only."""
    path, _, test_logs = trainer_cache
    out = tmp_path_factory.mktemp("whole") / "whole"
    handler = _Records()
    logging.getLogger().addHandler(handler)
    try:
        result = run(_experiment(test_logs), path, out, progress=False)
    finally:
        logging.getLogger().removeHandler(handler)
    return out, result, [r.getMessage() for r in handler.records]


@pytest.fixture(scope="module")
def paused_run(trainer_cache, tmp_path_factory):
    """A run directory of ``_experiment`` with 2 steps planned, paused after the first (checkpoint of step 1),
    for the tests that check what a resume or a reader refuses. Treat it as read-only."""
    path, _, test_logs = trainer_cache
    out = tmp_path_factory.mktemp("paused") / "r"
    run(_experiment(test_logs, "train.max_steps=2", "train.pause_after_step=1"), path, out, progress=False)
    return out


def test_lr_schedule_warmup_then_cosine_to_min():
    cfg = TrainConfig(lr=2e-4, min_lr=1e-6, warmup_fraction=0.1)
    total = 100
    assert lr_at(0, total, cfg) == pytest.approx(2e-4 / 10)  # warm-up over the first 10 steps
    assert lr_at(4, total, cfg) == pytest.approx(2e-4 * 5 / 10)
    assert lr_at(9, total, cfg) == pytest.approx(2e-4)  # peak at the end of warm-up
    assert lr_at(10, total, cfg) == pytest.approx(2e-4)  # cosine starts at the peak
    mid = 10 + (total - 10 - 1) / 2
    assert lr_at(int(mid), total, cfg) == pytest.approx(1e-6 + 0.5 * (2e-4 - 1e-6) * (1 + math.cos(math.pi * 44 / 89)))
    assert lr_at(total - 1, total, cfg) == pytest.approx(1e-6)  # last step at min_lr
    lrs = [lr_at(s, total, cfg) for s in range(10, total)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))


def test_release_lr_schedule_is_torchs_linear_lr_then_cosine_annealing():
    """``train.lr_schedule: release`` gives, step for step, the LR torch's LinearLR(0.01) -> CosineAnnealingLR
    chained by SequentialLR (the public release's scheduler, stepped once per optimiser step) gives."""
    for total in (1, 7, 100, 1003):
        cfg = TrainConfig(lr=2e-4, min_lr=1e-6, warmup_fraction=0.1, lr_schedule="release")
        warmup = max(1, int(0.1 * total))
        opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=cfg.lr)
        sched = torch.optim.lr_scheduler.SequentialLR(opt, [
            torch.optim.lr_scheduler.LinearLR(opt, start_factor=0.01, end_factor=1.0, total_iters=warmup),
            torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, total - warmup), eta_min=cfg.min_lr),
        ], milestones=[warmup])
        for step in range(total):
            want = opt.param_groups[0]["lr"]
            assert lr_at(step, total, cfg) == pytest.approx(want, rel=1e-9, abs=1e-15), (total, step)
            opt.step()
            sched.step()
    assert lr_at(0, 100, TrainConfig(lr_schedule="release")) == pytest.approx(2e-6)  # 0.01 x lr, not lr / 10
    with pytest.raises(ConfigError, match=r"train\.lr_schedule"):
        TrainConfig(lr_schedule="onecycle")  # type: ignore[arg-type]


def test_global_batch_split_names_the_field_and_fix():
    cfg = TrainConfig(global_batch_size=512, micro_batch_size=16)
    assert cfg.grad_accum_steps(32) == 1 and cfg.grad_accum_steps(8) == 4 and cfg.grad_accum_steps(1) == 32
    with pytest.raises(ConfigError, match=r"train\.micro_batch_size.*world_size 3"):
        cfg.grad_accum_steps(3)
    with pytest.raises(ConfigError, match=r"train\.micro_batch_size"):
        TrainConfig(global_batch_size=512, micro_batch_size=48)


@pytest.mark.slow
def test_resume_is_bit_identical_to_an_uninterrupted_run(trainer_cache, whole_run, tmp_path):
    path, _, test_logs = trainer_cache
    # 14 training samples / 4 per step = 3 steps per epoch: stopping at step 2 is mid-epoch, 4 crosses an epoch.
    whole_dir, whole, _ = whole_run
    assert whole.finished and whole.step == 4
    rows = [json.loads(line) for line in (whole_dir / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in rows if "event" not in r]
    assert [r["step"] for r in steps] == [1, 2, 3, 4]
    for r in steps:  # the share of the batch each loss term was computed on
        fracs = [r[f"valid_frac_{t}"] for t in ("traj", "align", "wm", "ego")]
        assert all(0.0 <= f <= 1.0 for f in fracs), r
    part = run(_experiment(test_logs, "train.pause_after_step=2"), path, tmp_path / "part", progress=False)
    assert not part.finished and part.step == 2
    assert [s for s, _ in list_checkpoints(tmp_path / "part" / "checkpoints")] == [2]
    resumed = run(_experiment(test_logs), path, tmp_path / "part", resume=True, progress=False)
    assert resumed.finished and resumed.step == 4
    a, b = load_checkpoint(whole.checkpoint), load_checkpoint(resumed.checkpoint)
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k  # EMA target included
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert a["sampler"] == b["sampler"]
    # The metrics log of the resumed run has each step once, with the same losses as the whole run.
    steps = lambda p: [r for r in map(json.loads, (p / "metrics.jsonl").read_text().splitlines()) if "loss" in r]
    ra, rb = steps(whole_dir), steps(tmp_path / "part")
    assert [r["step"] for r in rb] == [1, 2, 3, 4]
    assert [r["loss"] for r in ra] == [r["loss"] for r in rb]
    for key in ("loss/traj", "loss/align", "loss/wm", "loss/ego", "lr", "samples_per_s", "data_wait_frac"):
        assert key in ra[0]
    # TensorBoard (installed with the test extra) mirrors the log; the resumed run purged the steps it redid.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    def scalars(p, tag):
        acc = EventAccumulator(str(p / "tensorboard"))
        acc.Reload()
        return [(e.step, e.value) for e in acc.Scalars(tag)]

    tb_whole, tb_part = scalars(whole_dir, "loss"), scalars(tmp_path / "part", "loss")
    assert [st for st, _ in tb_part] == [1, 2, 3, 4] and tb_part == tb_whole
    assert tb_whole == [(r["step"], pytest.approx(r["loss"], rel=1e-6)) for r in ra]
    assert len(list((tmp_path / "part" / "tensorboard").glob("events.out.tfevents.*"))) == 2  # two runs, one log
    # Validation on the held-out log ran at the end.
    assert whole.val["val/num_samples"] == 7 and whole.val["val/l2_4s"] > 0


@pytest.mark.slow
def test_validation_reports_the_metrics_evaluation_reports_on_the_same_samples(trainer_cache, whole_run):
    """val/l2_{t}s during training is latentwam.evaluate.trajectory_metrics over the held-out samples, the
    function `wam-train eval --subset val` reports: a user reads one metric, not two definitions of it."""
    path, _, _ = trainer_cache
    _, result, _ = whole_run
    assert result.val is not None and result.checkpoint is not None
    ev = evaluate(result.checkpoint, str(path), subset="val", vision_check=False, fit_ego_baseline=False,
                  ego_status=False)
    assert result.val["val/num_samples"] == ev["num_samples"] == 7
    # The same weights on the same samples; float32 forward passes over batches of other sizes (4 here, 8 in
    # eval) may round differently in the last bits: relative 1e-5 of metres-sized values.
    for key in ("l2_1s", "l2_2s", "l2_3s", "l2_4s", "l2_avg_4s", "ade", "fde", "heading_error"):
        assert result.val[f"val/{key}"] == pytest.approx(ev["model"][key], rel=1e-5, abs=1e-6), key


@pytest.mark.slow
def test_workers_with_shared_slots_train_exactly_as_the_main_process(trainer_cache, whole_run, tmp_path, caplog,
                                                                      monkeypatch):
    """The training loop on a forkserver worker filling shared batch slots (validation too) sees the same
    batches as reading in the main process (``whole_run``): identical losses and weights after 4 steps across an
    epoch. So does a run whose /dev/shm budget holds no slots: it trains on the DataLoader's own transfer and
    says so in one line, for its train and val loaders together."""
    import latentwam.shared_slots as shared_slots

    monkeypatch.setattr(shared_slots, "_WARNED", set())
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    path, _, test_logs = trainer_cache
    main_dir, ref, ref_warnings = whole_run
    workers = ("data.num_workers=1", "data.shared_batches=true", "data.prefetch_factor=1")
    got = run(_experiment(test_logs, *workers), path, tmp_path / "workers", progress=False)
    assert not ref_warnings and not [r for r in caplog.records if r.levelno >= logging.WARNING]
    small = run(_experiment(test_logs, *workers, "data.shm_budget_gb=0.000001"), path, tmp_path / "small",
                progress=False)
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and warnings[0].startswith("data.shared_batches is off for this run"), warnings
    assert "data.shm_budget_gb 1e-06 GiB" in warnings[0] and "--shm-size" in warnings[0]
    a = load_checkpoint(ref.checkpoint)
    losses = lambda p: [r["loss"] for r in map(json.loads, (p / "metrics.jsonl").read_text().splitlines())
                        if "loss" in r]
    for name, res in (("workers", got), ("small", small)):
        b = load_checkpoint(res.checkpoint)
        for k in a["model"]:
            assert torch.equal(a["model"][k], b["model"][k]), (name, k)
        assert losses(main_dir) == losses(tmp_path / name) and len(losses(tmp_path / name)) == 4
        assert ref.val == res.val


@pytest.mark.slow
def test_kill_at_a_checkpoint_write_then_resume_is_bit_identical(trainer_cache, tmp_path):
    """SIGKILL (wamcore.faults) between writing the step-2 checkpoint's temp file and its rename, i.e. the
    newest checkpoint is lost at the worst moment: the resume starts from the checkpoint before it (step 1),
    ends with the uninterrupted run's weights, bit for bit, and leaves no temp file. (Steps of one sample
    and no held-out log to validate on: what is compared is the checkpoints, so the runs do no more.)"""
    path, _, _ = trainer_cache
    train_bin = str(Path(sys.executable).with_name("wam-train"))
    sets = [*FAST, "train.global_batch_size=1", "train.micro_batch_size=1", "train.max_steps=3",
            "train.checkpoint_every=1", "train.keep_checkpoints=3"]

    def args(out, *extra):
        return [train_bin, "run", "--config", str(REPO / "configs/demo.yaml"), "--cache", str(path), "--out",
                str(out), *[a for s in sets for a in ("--set", s)], *extra]

    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # the same thread count in every run: the same bits
    whole = subprocess.run(args(tmp_path / "whole"), env=env, capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr[-3000:]
    point = "before_rename:*/step-00000002.pt"
    killed = subprocess.run(args(tmp_path / "part"), env={**env, faults.ENV_VAR: point}, capture_output=True,
                            text=True, timeout=600)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    ckpts = tmp_path / "part" / "checkpoints"
    assert [s for s, _ in list_checkpoints(ckpts)] == [1] and any(p.name.startswith(".step-") for p in ckpts.iterdir())
    resumed = subprocess.run(args(tmp_path / "part", "--resume"), env=env, capture_output=True, text=True,
                             timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert [s for s, _ in list_checkpoints(ckpts)] == [1, 2, 3]
    assert not [p.name for p in ckpts.iterdir() if p.name.startswith(".")]  # the killed write's temp is gone
    a = load_checkpoint(tmp_path / "whole" / "checkpoints" / "step-00000003.pt")
    b = load_checkpoint(ckpts / "step-00000003.pt")
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k


@pytest.mark.slow
def test_resume_refuses_a_changed_config_naming_the_field(trainer_cache, paused_run):
    path, _, test_logs = trainer_cache
    with pytest.raises(RuntimeError, match=r"train\.lr"):
        run(_experiment(test_logs, "train.max_steps=2", "train.lr=0.5"), path, paused_run, resume=True,
            progress=False)


def test_trainer_refuses_a_mismatching_cache_naming_the_field(trainer_cache, tmp_path):
    path, _, test_logs = trainer_cache
    with pytest.raises(CacheMismatchError, match=r"model\.geometry\.teacher_feature_dim: model 2048, cache 64"):
        run(_experiment(test_logs, "model.geometry.teacher_feature_dim=2048"), path, tmp_path / "x", progress=False)
    assert not (tmp_path / "x" / "checkpoints").exists()  # refused before anything was written


def _build_variant(demo_dataset, base: Path, name: str, **build) -> Path:
    """A cache of the test logs built like the trainer cache but with ``build`` changed (cameras, preprocess)."""
    from pipeline.build import run_build
    from pipeline.build_config import BuildConfig

    out = base / f"{name}.zarr"
    run_build(BuildConfig(out=str(out), split=demo_dataset.test_split, data_root=str(demo_dataset.root),
                          devkit_root=str(demo_dataset.devkit_root), teacher="tiny",
                          teacher_options={"feature_dim": 64}, workers=0, progress=False, **build))
    return out


@pytest.mark.slow
def test_a_checkpoint_refuses_caches_whose_views_come_in_another_order_or_preprocessing(trainer_cache, demo_dataset,
                                                                                          paused_run, tmp_path):
    """The model config records only the camera count and crop size; the checkpoint records the training
    cache's camera order and preprocessing, so a cache with the same shapes but swapped views (the planner
    would read its left camera as its right one) or another resize filter is refused, naming both values."""
    from latentwam.evaluate import evaluate, predict
    from latentwam.visualize import render_attention
    from pipeline.splits import SampleConfig

    _, _, test_logs = trainer_cache
    same = _build_variant(demo_dataset, tmp_path, "same", preprocess=demo_dataset.preprocess_config())
    assert evaluate(str(paused_run), str(same))["model"]["num_samples"] > 0  # same contract: accepted
    swapped = _build_variant(demo_dataset, tmp_path, "swapped", preprocess=demo_dataset.preprocess_config(),
                             sample=SampleConfig(cameras=("CAM_R0", "CAM_F0", "CAM_L0")))
    linear = _build_variant(demo_dataset, tmp_path, "linear",
                            preprocess=demo_dataset.preprocess_config(interpolation="linear"))
    views = (r"cameras of the training cache: model \['CAM_L0', 'CAM_F0', 'CAM_R0'\], "
             r"cache \['CAM_R0', 'CAM_F0', 'CAM_L0'\]")
    for call in (lambda c: evaluate(str(paused_run), str(c)), lambda c: predict(str(paused_run), str(c)),
                 lambda c: render_attention(paused_run, c, tmp_path / "a.png")):
        with pytest.raises(CacheMismatchError, match=views):
            call(swapped)
        with pytest.raises(CacheMismatchError, match=r"preprocessing of the training cache: .*'interpolation': 'area'"
                                                      r".*'interpolation': 'linear'"):
            call(linear)
    with pytest.raises(CacheMismatchError, match=views):  # a resumed run goes on with the views it learnt
        run(_experiment(test_logs, "train.max_steps=2"), swapped, paused_run, resume=True, progress=False)


@pytest.mark.slow
def test_two_gloo_ranks_see_disjoint_samples_and_end_identical(trainer_cache, tmp_path):
    path, _, test_logs = trainer_cache
    out = tmp_path / "ddp"
    args = ["run", "--config", str(REPO / "configs/demo.yaml"), "--cache", str(path), "--out", str(out), "--quiet"]
    for s in [*FAST, f"data.val_logs={json.dumps(test_logs)}", "train.max_steps=3", "train.trace_samples=true"]:
        args += ["--set", s]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         "-m", "latentwam.cli", *args],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    seen = {}
    for r in (0, 1):
        lines = (out / "trace" / f"rank_{r}.txt").read_text().splitlines()
        seen[r] = [int(i) for line in lines for i in line.split()[1:]]
        assert len(seen[r]) == 3 * 2  # 3 steps x micro-batch 2 (global 4 = 2 ranks x 2, no accumulation)
    assert not set(seen[0]) & set(seen[1])
    from cache.index import read_samples_table

    logs = read_samples_table(path).log
    assert all(logs[i] not in test_logs for i in seen[0] + seen[1])  # the held-out log is never trained on
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    digests = next(r["param_sha256"] for r in records if r.get("event") == "replicas")
    assert len(digests) == 2 and digests[0] == digests[1]
    start = next(r for r in records if r.get("event") == "start")
    assert start["world_size"] == 2 and start["grad_accum_steps"] == 1


@pytest.mark.slow
def test_eval_json_reports_model_and_constant_velocity_on_the_same_samples(trainer_cache, trained_run):
    path, _, test_logs = trainer_cache
    res = CliRunner().invoke(cli, ["eval", "--checkpoint", str(trained_run), "--cache", str(path), "--subset", "val",
                                   "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["num_samples"] == 7
    for side in ("model", "constant_velocity"):
        for key in ("l2_1s", "l2_2s", "l2_3s", "l2_4s", "ade", "fde", "heading_error", "per_command"):
            assert key in r[side], (side, key)
    assert 0 < r["model"]["ego_status"]["command_accuracy"] <= 1 or r["model"]["ego_status"]["command_accuracy"] == 0
    # The baseline is recomputed here from the cache's own arrays: same samples, NAVSIM's CV agent.
    from cache.index import read_samples_table

    logs = read_samples_table(path).log
    idx = [i for i, log in enumerate(logs) if log in test_logs]
    b = CacheReader(path, images=False, features=False).get_batch(idx)
    status_now = b["ego_status"][np.arange(len(idx)), b["current_index"]]
    expect = trajectory_metrics(constant_velocity_trajectory(status_now), b["trajectory"])
    for key in ("l2_1s", "l2_4s", "ade", "fde"):
        assert r["constant_velocity"][key] == pytest.approx(expect[key], rel=1e-9)
    text = CliRunner().invoke(cli, ["eval", "--checkpoint", str(trained_run), "--cache", str(path), "--subset", "val"])
    assert text.exit_code == 0 and "constant velocity" in text.stdout and "L2@4s" in text.stdout


def test_predict_writes_a_submission_for_every_token(trainer_cache, trained_run, tmp_path):
    path, _, _ = trainer_cache
    out = tmp_path / "submission.pkl"
    res = CliRunner().invoke(cli, ["predict", "--checkpoint", str(trained_run), "--cache", str(path), "--out", str(out),
                                   "--team-name", "t", "--country", "Germany"])
    assert res.exit_code == 0, res.output
    data = out.read_bytes()
    assert b"numpy._core" not in data
    assert ("navsim.common.dataclasses", "Trajectory") in pickle_globals(data)
    tokens = CacheReader(path).tokens
    for t in tokens:  # every token is a key of the first-stage dict
        assert t.encode() in data


def test_visualize_and_plot_write_pictures(trainer_cache, trained_run, tmp_path):
    path, _, _ = trainer_cache
    att = tmp_path / "attention.png"
    res = CliRunner().invoke(cli, ["visualize", "--checkpoint", str(trained_run), "--cache", str(path),
                                   "--out", str(att)])
    assert res.exit_code == 0, res.output
    img = cv2.imread(str(att))
    from cache.index import read_samples_table

    rows = len({int(c) for c in read_samples_table(path).command} & {0, 1, 2})  # one per command (Fig. 4)
    assert img.shape == (rows * (26 + 224), 3 * 448, 3)  # label band + the 3 views side by side per row
    assert img[26:250].std() > 10  # real crops under a heat map, not a blank canvas
    curve = tmp_path / "loss.png"
    res = CliRunner().invoke(cli, ["plot", str(trained_run), "--out", str(curve)])
    assert res.exit_code == 0, res.output
    plot = cv2.imread(str(curve))
    blue = np.all(plot == np.array([180, 119, 31], np.uint8), axis=-1)  # the first series' colour
    assert blue.sum() > 20
    bad = CliRunner().invoke(cli, ["plot", str(tmp_path / "nothing.jsonl"), "--out", str(curve)])
    assert bad.exit_code == 2 and "cannot read metrics log" in bad.output


def test_cli_run_refuses_to_overwrite_and_resumes_from_the_recorded_config(trainer_cache, trained_run):
    path, _, _ = trainer_cache
    again = CliRunner().invoke(cli, ["run", "--config", str(REPO / "configs/demo.yaml"), "--cache", str(path),
                                     "--out", str(trained_run), "--quiet"])
    assert again.exit_code == 2 and "already holds checkpoints" in again.output and "--resume" in again.output
    # --resume with no --config continues from the checkpoint's own config; a finished run stays finished.
    res = CliRunner().invoke(cli, ["run", "--cache", str(path), "--out", str(trained_run), "--resume", "--quiet"])
    assert res.exit_code == 0, res.output
    assert "finished: 2/2 steps" in res.output


def _old_form(config: dict) -> dict:
    """``config`` as checkpoints recorded it before the trainer read the preprocessing from the cache: the
    data section re-declaring cameras, resize, crop and filter, the encoder's crop named image_size_hw, and
    the keys renamed since (model.encoder.compression, train.stop_at_step)."""
    old = json.loads(json.dumps(config))
    old["model"]["encoder"]["compression"] = old["model"]["encoder"].pop("use_scene_queries")
    old["train"]["stop_at_step"] = old["train"].pop("pause_after_step")
    old["data"] = {"cameras": ["CAM_L0", "CAM_F0", "CAM_R0"], "resize_hw": [256, 455], "crop_hw": [224, 448],
                   "interpolation": "area", **old["data"]}
    old["model"]["encoder"]["image_size_hw"] = old["model"]["encoder"].pop("crop_hw")
    return old


@pytest.mark.slow
def test_checkpoint_with_a_config_of_the_old_form_still_evaluates_and_resumes(trainer_cache, trained_run, tmp_path):
    """A checkpoint whose recorded config has the retired data.* keys and the old names of renamed keys loads in
    the current form: eval gives the same metrics as the checkpoint it was made from, and --resume without a
    config continues it."""
    path, _, _ = trainer_cache
    state = load_checkpoint(trained_run)
    old = _old_form(state["config"])
    assert "image_size_hw" in old["model"]["encoder"] and "cameras" in old["data"] and "stop_at_step" in old["train"]
    out = tmp_path / "old"
    state = torch.load(state["path"], weights_only=False)
    state["config"] = old
    save_checkpoint(out / "checkpoints" / Path(load_checkpoint(trained_run)["path"]).name, state)
    loaded = load_checkpoint(out)
    assert loaded["config"] == load_checkpoint(trained_run)["config"]  # migrated to the current form
    args = ["--cache", str(path), "--subset", "val", "--json"]
    new = CliRunner().invoke(cli, ["eval", "--checkpoint", str(trained_run), *args])
    got = CliRunner().invoke(cli, ["eval", "--checkpoint", str(out), *args])
    assert new.exit_code == 0 and got.exit_code == 0, got.output
    drop = lambda r: {k: v for k, v in json.loads(r.stdout).items() if k != "checkpoint"}
    assert drop(got) == drop(new)
    res = CliRunner().invoke(cli, ["run", "--cache", str(path), "--out", str(out), "--resume", "--quiet"])
    assert res.exit_code == 0 and "finished: 2/2 steps" in res.output, res.output


def test_yaml_with_a_retired_key_is_an_unknown_key_naming_its_replacement(tmp_path):
    yaml_path = tmp_path / "old.yaml"
    yaml_path.write_text((REPO / "configs/demo.yaml").read_text().replace("    crop_hw: [224, 448]\n",
                                                                        "    image_size_hw: [224, 448]\n"))
    with pytest.raises(ConfigError) as exc:
        load_experiment(yaml_path)
    msg = str(exc.value)
    assert str(yaml_path) in msg and "unknown key(s) ['model.encoder.image_size_hw']" in msg
    assert "hint: model.encoder.image_size_hw: renamed model.encoder.crop_hw" in msg
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['data.cameras'\].*hint: data.cameras: the cache's own "
                                          r"camera order"):
        load_experiment(REPO / "configs/demo.yaml", ["data.cameras=[CAM_L0,CAM_F0,CAM_R0]"])
