"""Open-loop evaluation of a trained planner beside NAVSIM's constant-velocity baseline, on the same samples.

Metrics on the (x, y) of the 8 poses at 0.5..4.0 s, in metres, local to the current ego pose:

* ``l2_{1,2,3,4}s``: mean over samples of the displacement at exactly that time (pose 2t - 1). This is the
  point-wise convention; the ST-P3 "average up to t" variant is ``l2_avg_{t}s``.
* ``ade`` (mean over all 8 poses), ``fde`` (the last pose); ``heading_error`` (mean absolute wrapped
  heading difference over all poses, rad) and ``heading_error_4s``.
* ``per_command``: the same per driving command (left, forward, right, unknown) with sample counts.
* ``by_scene_kind``: the same ``trajectory_metrics`` of the model and of every baseline and variant below, per
  kind of the ground-truth future (stopping, starting, turning, lateral, steady: ``latentwam.scene_kinds``,
  from the targets and current ego status only) and per driving command, with sample counts; a group with
  fewer than ``min_samples`` samples reports its count only (``too_few_samples``). Its ``thresholds`` and
  ``precedence`` say how the kinds were drawn.
* For the model, ``ego_status``: accuracy of the world model's ego-status decoders on the future frames it
  predicts (command accuracy, velocity and acceleration mean absolute error), where those frames exist.

The baseline is NAVSIM's ``ConstantVelocityAgent`` (navsim/agents/constant_velocity_agent.py): straight ahead
along x at the current frame's speed |(vx, vy)|, heading 0. With a training cache, a second baseline sees the
ego status only: ``ego_mlp``, a small MLP on velocity, acceleration and command (latentwam.ego_baseline).

Vision-reliance check (on by default): the same checkpoint plans the same samples twice more with its camera
input replaced, ``images_grey`` (every crop uint8 128) and ``images_shuffled`` (each sample sees the crops of
another evaluated sample; its ego status, command and target stay its own). ``vision_reliance`` = 1 -
L2@4s(model) / L2@4s(images_shuffled): about 0 for a planner that ignores its cameras, towards 1 the more the
cameras help. The replacement happens in the batch, never in the store: no extra cache reads (see
``shuffled_crop_sources`` for which sample sees whose crops).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cache.index import read_samples_table
from cache.metric_cache import MetricCache, read_metric_cache
from cache.reader import CacheReader
from cache.sample import (ACCELERATION_SLICE, COMMAND_NAMES, COMMAND_SLICE, NUM_TRAJECTORY_POSES, POSE_INTERVAL_S,
                          VELOCITY_SLICE)
from wamcore.device import resolve_device
from wamcore.progress import Progress
from wamcore.rigid import wrap_angle

from latentwam import driving_score, ego_baseline, failure_pictures, scene_kinds
from latentwam.checkpoint import load_trained_model
from latentwam.cache_fit import check_cache_compatible
from latentwam.dataset import CacheDataset, build_loader
from latentwam.driving_score import DEFAULT_CONFIG as DEFAULT_SCORE_CONFIG, DrivingScoreConfig
from latentwam.model import check_current_index
from latentwam.sampling import split_by_log
from latentwam.scene_kinds import DEFAULT_THRESHOLDS, KINDS, SceneKindThresholds

HORIZONS_S = (1, 2, 3, 4)
"""Seconds ahead at which the L2 displacement is reported."""

GREY = 128
"""The uint8 value of every crop in the ``images_grey`` variant (mid-grey: no edges, no colour)."""

VISION_CHECK_SEED = 0
"""Seed of the order in which the vision check reads the evaluated samples (``shuffled_crop_sources``)."""


def constant_velocity_trajectory(ego_status: np.ndarray, num_poses: int = NUM_TRAJECTORY_POSES,
                                 interval_s: float = POSE_INTERVAL_S) -> np.ndarray:
    """(N, 8) current-frame ego status -> (N, num_poses, 3) NAVSIM constant-velocity poses."""
    speed = np.linalg.norm(ego_status[:, VELOCITY_SLICE].astype(np.float64), axis=-1)  # (N,)
    t = interval_s * np.arange(1, num_poses + 1)  # (P,)
    poses = np.zeros((len(speed), num_poses, 3))
    poses[..., 0] = speed[:, None] * t[None, :]
    return poses


def trajectory_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Mean displacement / heading metrics of (N, P, 3) predictions against (N, P, 3) targets."""
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must both be (N, P, 3)")
    pred = pred.astype(np.float64)
    gt = gt.astype(np.float64)
    disp = np.linalg.norm(pred[..., :2] - gt[..., :2], axis=-1)  # (N, P)
    heading = np.abs(wrap_angle(pred[..., 2] - gt[..., 2]))  # (N, P)
    out: dict[str, float] = {}
    if len(pred) == 0:
        return {"num_samples": 0}
    for t in HORIZONS_S:
        k = int(round(t / POSE_INTERVAL_S))  # poses at 0.5 s steps: pose k-1 is at t seconds
        if k <= pred.shape[1]:
            out[f"l2_{t}s"] = float(disp[:, k - 1].mean())
            out[f"l2_avg_{t}s"] = float(disp[:, :k].mean())
    out["ade"] = float(disp.mean())
    out["fde"] = float(disp[:, -1].mean())
    out["heading_error"] = float(heading.mean())
    out["heading_error_4s"] = float(heading[:, -1].mean())
    out["num_samples"] = int(len(pred))
    return out


def metrics_by_command(pred: np.ndarray, gt: np.ndarray, command: np.ndarray) -> dict[str, Any]:
    """``trajectory_metrics`` overall plus a ``per_command`` breakdown (commands with samples only)."""
    out: dict[str, Any] = trajectory_metrics(pred, gt)
    per: dict[str, Any] = {}
    for c, name in enumerate(COMMAND_NAMES):
        sel = command == c
        if sel.any():
            per[name] = trajectory_metrics(pred[sel], gt[sel])
    out["per_command"] = per
    return out


@dataclass(frozen=True)
class WorldTruth:
    """What a metric cache adds to ``metrics_by_scene_kind``: each planner's ``driving_score.score_plans``
    arrays and, from world records, the (N,) scene labels and the world's label names (None without them)."""

    scores: dict[str, dict[str, np.ndarray]]
    labels: np.ndarray | None
    label_names: tuple[str, ...]
    metric_cache: MetricCache | None = None
    rows: np.ndarray | None = None  # (N,) each sample's row in ``metric_cache``


def scene_groups(gt: np.ndarray, command: np.ndarray, status: np.ndarray, thresholds: SceneKindThresholds,
                 truth: WorldTruth | None = None) -> dict[str, dict[str, np.ndarray]]:
    """The (N,) masks ``by_scene_kind`` reports, by section: ``kinds`` (of the targets), ``commands`` and, where
    ``truth`` has the world's labels, ``world_events``."""
    kind = scene_kinds.classify(gt, status, thresholds)  # (N,)
    groups = {"kinds": {name: kind == k for k, name in enumerate(KINDS)},
              "commands": {name: command == c for c, name in enumerate(COMMAND_NAMES)}}
    if truth is not None and truth.labels is not None:
        groups["world_events"] = {name: truth.labels == name for name in truth.label_names}
    return groups


def metrics_by_scene_kind(plans: dict[str, np.ndarray], gt: np.ndarray, command: np.ndarray, status: np.ndarray,
                          thresholds: SceneKindThresholds = DEFAULT_THRESHOLDS,
                          truth: WorldTruth | None = None) -> dict[str, Any]:
    """``trajectory_metrics`` of each planner in ``plans`` (name -> (N, P, 3) plans of the same samples) per
    scene kind of the (N, P, 3) targets ``gt`` (classified with the (N, 8) current ego status ``status``) and
    per (N,) ``command``. Every kind and command is listed, each with ``num_samples`` (the kinds' counts, like
    the commands', add up to N) and ``too_few_samples``; a group of at least ``thresholds.min_samples``
    samples has one metrics dict per planner besides, with its ``navsim_style`` score summary when ``truth``
    holds scores. ``world_events`` groups the samples by the world's own labels where ``truth`` has them
    (else it is None and ``world_events_unavailable`` says why)."""
    groups = scene_groups(gt, command, status, thresholds, truth)
    out: dict[str, Any] = {"thresholds": thresholds.as_dict(), "precedence": list(KINDS)}
    if "world_events" not in groups:
        out["world_events"] = None
        out["world_events_unavailable"] = ("no metric cache given" if truth is None else
                                           "the metric cache has no world records (not the embedded world)")
    scores = truth.scores if truth is not None else {}
    for section, masks in groups.items():
        out[section] = {name: _group_metrics(plans, gt, sel, thresholds.min_samples, scores)
                        for name, sel in masks.items()}
    return out


def _group_metrics(plans: dict[str, np.ndarray], gt: np.ndarray, sel: np.ndarray, min_samples: int,
                   scores: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    """One group of ``metrics_by_scene_kind``: its count, and each planner's metrics on ``sel`` (an (N,) bool
    mask) when it has at least ``min_samples`` samples (with its score summary where ``scores`` has it)."""
    n = int(sel.sum())
    if n < min_samples:
        return {"num_samples": n, "too_few_samples": True}
    out: dict[str, Any] = {"num_samples": n, "too_few_samples": False}
    for name, pred in plans.items():
        out[name] = trajectory_metrics(pred[sel], gt[sel])
        if name in scores:
            out[name]["navsim_style"] = driving_score.summarize(scores[name], sel)
    return out


@dataclass
class EgoStatusAccumulator:
    """Running sums for the ego-status decoder accuracy over (sample, future frame) pairs that exist."""

    n: int = 0
    cmd_correct: int = 0
    vel_abs: float = 0.0
    acc_abs: float = 0.0

    def add(self, cmd_logits: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray,
            target_status: np.ndarray, mask: np.ndarray) -> None:
        """(B, T', 4), (B, T', 2), (B, T', 2) predictions; (B, T', 8) target status; (B, T') bool mask."""
        m = mask.astype(bool)
        if not m.any():
            return
        cmd_t = target_status[..., COMMAND_SLICE].argmax(-1)
        self.n += int(m.sum())
        self.cmd_correct += int((cmd_logits.argmax(-1) == cmd_t)[m].sum())
        self.vel_abs += float(np.abs(velocity - target_status[..., VELOCITY_SLICE])[m].mean(-1).sum())
        self.acc_abs += float(np.abs(acceleration - target_status[..., ACCELERATION_SLICE])[m].mean(-1).sum())

    def result(self) -> dict[str, float] | None:
        if self.n == 0:
            return None
        return {
            "command_accuracy": self.cmd_correct / self.n,
            "velocity_mae": self.vel_abs / self.n,
            "acceleration_mae": self.acc_abs / self.n,
            "num_frames": self.n,
        }


# ----------------------------------------------------------------------------------------------- driver


def _subset_indices(cache: str, subset: str, experiment) -> tuple[Any, str]:
    """Sample indices of ``subset``: all samples, or the checkpoint config's held-out (val) / training logs."""
    samples = read_samples_table(cache)
    if subset == "all":
        return np.arange(len(samples.log)), "all samples"
    # The trainer's own split (train.py), so `--subset val` is exactly what training validated on.
    train_idx, val_idx = split_by_log(samples.log, experiment.data, tokens=samples.token)
    if subset == "val":
        if not len(val_idx):
            raise ValueError(f"{cache}: the checkpoint's config holds out no logs of this cache (data.val_logs / "
                             "data.val_split / data.val_scene_filter / data.val_fraction); use --subset all on "
                             "a held-out cache")
        return val_idx, "held-out logs of the training config"
    return train_idx, "training logs"


def _loader(cache: str, indices, experiment, batch_size: int, device, num_workers: int):
    dcfg = experiment.data
    dcfg.num_workers = num_workers
    dcfg.persistent_workers = False
    ds = CacheDataset(cache, indices, features=False)  # planning and the ego decoders need no teacher features
    return build_loader(ds, None, batch_size=batch_size, cfg=dcfg, device=device, drop_last=False)


def model_batch(batch: dict, experiment, device) -> dict:
    """The batch on ``device`` for ``plan`` / the eval forward. Neither reads teacher features in 'distill'
    mode (only the training loss does), but the model's input check asks for their shape: a stride-0 zero
    view satisfies it without reading 2048-d features from the cache or allocating them."""
    mcfg = experiment.model
    check_current_index(batch, mcfg)  # on the CPU batch: forward and plan check only shapes (no host read)
    out = {k: v.to(device) for k, v in batch.items()}
    if mcfg.geometry.mode == "distill" and "features" not in out:
        b, t = out["images"].shape[:2]
        gh, gw = mcfg.encoder.grid_hw
        out["features"] = torch.zeros((), dtype=torch.float16, device=device).expand(
            b, t, mcfg.num_cameras, gh * gw, mcfg.geometry.teacher_feature_dim)
    return out


# ----------------------------------------------------------------------------------------------- vision check


def shuffled_crop_sources(num_samples: int, batch_size: int,
                          seed: int = VISION_CHECK_SEED) -> tuple[np.ndarray, np.ndarray]:
    """(order, source) of the ``images_shuffled`` variant over ``num_samples`` evaluated samples.

    ``batch_size`` >= 2 (``evaluate`` reads at least 2 samples per batch with the vision check on).
    ``order`` (a seeded permutation) is the order in which the evaluation reads the samples, so that a loader
    batch of ``batch_size`` holds samples from all over the cache rather than neighbouring frames of one log
    (whose crops look alike). ``source[p]`` is the read position whose crops the sample read at position ``p``
    sees: within each batch a cyclic shift (position i takes the crops of i + 1, the last those of the first),
    so the samples of a batch swap crops among themselves and no image is read twice. A last batch of one
    sample takes the crops of the previous batch's first sample (the one sample whose crops are seen twice).
    No position is its own source; with a single evaluated sample there is no other sample and ``source`` is
    empty. Deterministic: the same (num_samples, batch_size, seed) give the same arrays.
    """
    if batch_size < 2:
        raise ValueError(f"the shuffled-crops check needs batches of at least 2 samples, got {batch_size}")
    order = np.random.default_rng(seed).permutation(num_samples)
    if num_samples < 2:
        return order, np.zeros(0, np.int64)
    source = np.empty(num_samples, np.int64)
    for start in range(0, num_samples, batch_size):
        b = min(batch_size, num_samples - start)
        source[start:start + b] = start + (np.arange(b) + 1) % b if b > 1 else start - batch_size
    return order, source


def grey_images(batch: dict) -> dict:
    """``batch`` with every crop of every frame replaced by uint8 ``GREY`` (the other keys shared)."""
    return {**batch, "images": torch.full_like(batch["images"], GREY)}


def swapped_images(batch: dict, source: np.ndarray, previous: torch.Tensor | None = None) -> dict:
    """``batch`` whose sample i has the crops (all frames) of sample ``source[i]`` of the batch; a negative
    ``source[i]`` takes ``previous`` (one sample's crops, (1, T, M, H, W, 3)) instead. The other keys (ego
    status, command, target) are the batch's own."""
    images = batch["images"]
    if (source < 0).any():
        if previous is None:
            raise ValueError("a negative crop source needs the previous batch's crops")
        images = torch.cat([images, previous.to(images.device)])
        source = np.where(source < 0, len(batch["images"]), source)
    return {**batch, "images": images[torch.from_numpy(source).to(images.device)]}


@dataclass
class PlansAndTargets:
    """What the evaluation loop keeps per batch (samples with a full target only): the plans (as they are and
    with grey / swapped crops), the targets, commands and current ego status; concatenated at the end."""

    preds: list[np.ndarray]
    grey: list[np.ndarray]
    shuffled: list[np.ndarray]
    gts: list[np.ndarray]
    cmds: list[np.ndarray]
    status: list[np.ndarray]
    samples: list[np.ndarray]  # (B',) cache sample indices
    skipped: int = 0


def _run_loader(loader, model, experiment, device, source: np.ndarray | None, use_ego: bool,
                ego: EgoStatusAccumulator, bar: Progress) -> PlansAndTargets:
    """Plan every batch (and the vision-check variants when ``source`` is given: read positions in
    ``shuffled_crop_sources`` order); each batch is read from the cache once."""
    c = PlansAndTargets([], [], [], [], [], [], [])
    start, previous = 0, None
    for batch in loader:
        valid = batch["trajectory_valid"].numpy().astype(bool)
        b = len(valid)
        batch_d = model_batch(batch, experiment, device)
        c.preds.append(model.plan(batch_d)["trajectory"].float().cpu().numpy()[valid])  # the inference path
        if source is not None:
            c.grey.append(model.plan(grey_images(batch_d))["trajectory"].float().cpu().numpy()[valid])
            local = source[start:start + b] - start  # negative: the previous batch's first sample
            if len(local):  # empty with a single evaluated sample
                shuffled = swapped_images(batch_d, local, previous)
                c.shuffled.append(model.plan(shuffled)["trajectory"].float().cpu().numpy()[valid])
            if len(source) - (start + b) == 1:  # the next batch is one sample: it takes this batch's first crops
                previous = batch_d["images"][:1].clone()  # a copy: the batch may live in a loader's reused slot
        cur = batch["current_index"].numpy()
        c.status.append(batch["ego_status"].numpy()[np.arange(b), cur][valid])  # (B', 8) current frame
        c.gts.append(batch["trajectory"].numpy()[valid])
        c.cmds.append(batch["command"].numpy()[valid])
        c.samples.append(batch["sample_index"].numpy()[valid])
        c.skipped += int((~valid).sum())
        if use_ego:
            out = model(batch_d)
            ego.add(out["ego_command_logits"].float().cpu().numpy(), out["ego_velocity"].float().cpu().numpy(),
                    out["ego_acceleration"].float().cpu().numpy(), batch["ego_status"].numpy()[:, 1:],
                    out["world_valid"].cpu().numpy())
        start += b
        bar.update(b)
    return c


def vision_reliance(model_l2_4s: float, shuffled_l2_4s: float) -> float | None:
    """1 - L2@4s(model) / L2@4s(images_shuffled); None when the shuffled L2 is 0 (nothing to compare)."""
    return 1.0 - model_l2_4s / shuffled_l2_4s if shuffled_l2_4s > 0 else None


def evaluate(checkpoint: str, cache: str, *, subset: str = "all", batch_size: int = 8,
             device: str | torch.device = "cpu", num_workers: int = 0, ego_status: bool = True,
             vision_check: bool = True, ego_baseline_cache: str | None = None,
             fit_ego_baseline: bool = True,
             scene_kind_thresholds: SceneKindThresholds = DEFAULT_THRESHOLDS, metric_cache: str | None = None,
             score_config: DrivingScoreConfig = DEFAULT_SCORE_CONFIG, render_worst: int = 0,
             render_out: str | None = None) -> dict[str, Any]:
    """Open-loop metrics of the checkpoint's planner and of the constant-velocity baseline on the same
    samples of ``cache`` (JSON-ready dict; see the module docstring for the metrics). ``device``: auto, cpu,
    cuda or cuda:N (wamcore.device).

    ``vision_check`` adds ``images_grey``, ``images_shuffled`` and ``vision_reliance``: two more ``plan``
    passes per batch on the batch already read (zero extra cache reads; the samples are read in the seeded
    order of ``shuffled_crop_sources``: the same bytes as in cache order, in more and shorter runs per batch;
    ``vision_check`` in the result records the seed and batch size that define who sees whose crops).
    ``ego_baseline_cache`` fits ``ego_mlp`` on that cache's samples
    (ego status, command and targets only) and adds its metrics on the same samples; without it (and with
    ``fit_ego_baseline``) the checkpoint's own training cache is used where it is on this machine, so every
    evaluation shows the model beside constant velocity and the ego-status MLP. ``by_scene_kind`` splits all of
    them by the kind of the ground-truth future and by command (``scene_kind_thresholds``). ``metric_cache``
    (``wam-cache metric-cache`` of the same split) adds ``navsim_style``: every planner's NAVSIM-style score
    and sub-scores (``latentwam.driving_score``), also per group of ``by_scene_kind``, which then groups by the
    world's own scene labels too (``world_events``) where the metric cache has world records. ``render_worst``
    N > 0 draws the model's N worst samples of every scene kind and world event into ``render_out``
    (``latentwam.failure_pictures``; worst by the NAVSIM-style score where there is one, else L2@4s) and lists
    the pictures under ``render_worst``."""
    if render_worst and not render_out:
        raise ValueError("render_worst needs an output folder (--out DIR)")
    device = resolve_device(str(device))  # first: a GPU this machine cannot give fails before the checkpoint loads
    model, experiment, info = load_trained_model(checkpoint, device=device)
    if experiment.model.geometry.mode == "concat":
        raise ValueError("evaluating the geometry 'concat' ablation needs teacher features at inference; "
                         "not supported by `wam-train eval`")
    reader = CacheReader(cache, images=False, features=False)
    check_cache_compatible(cache, reader.layout, experiment.model, info.get("trained_on"), reader.attrs)
    indices, subset_desc = _subset_indices(cache, subset, experiment)
    if ego_baseline_cache is None and fit_ego_baseline:
        ego_baseline_cache = _training_cache_if_here(info)
    ego_fit = ego_baseline.fit(*ego_baseline.training_arrays(ego_baseline_cache)) if ego_baseline_cache else None
    source = None
    if vision_check:
        batch_size = max(batch_size, 2)  # a batch of one has no other sample to swap crops with
        order, source = shuffled_crop_sources(len(indices), batch_size)
        indices = np.asarray(indices)[order]
    loader = _loader(cache, indices, experiment, batch_size, device, num_workers)
    ego = EgoStatusAccumulator()
    use_ego = ego_status and model.predicts_ego_status
    with torch.no_grad(), Progress(len(indices), "eval", unit="samples") as bar:
        c = _run_loader(loader, model, experiment, device, source, use_ego, ego, bar)
    gt, cmd, status = (np.concatenate(x) for x in (c.gts, c.cmds, c.status))
    plans = {"model": np.concatenate(c.preds), "constant_velocity": constant_velocity_trajectory(status)}
    result: dict[str, Any] = {
        "checkpoint": info["path"],
        "step": info["step"],
        "cache": str(cache),
        "subset": subset_desc,
        "num_samples": int(len(gt)),
        "skipped_without_target": c.skipped,
        "model": metrics_by_command(plans["model"], gt, cmd),
        "constant_velocity": metrics_by_command(plans["constant_velocity"], gt, cmd),
    }
    result["model"]["ego_status"] = ego.result() if use_ego else None
    if vision_check:
        result["vision_check"] = {"seed": VISION_CHECK_SEED, "batch_size": batch_size}
    plans.update(_add_variants(result, c, gt, cmd, status, ego_fit, ego_baseline_cache, vision_check))
    truth = None
    if metric_cache is not None:
        tokens = reader.tokens
        truth, result["navsim_style"] = world_truth(metric_cache, [tokens[i] for i in np.concatenate(c.samples)],
                                                    plans, gt, score_config)
    else:
        result["navsim_style"] = {"available": False, "reason": "no --metric-cache given (make one with "
                                                                "`wam-cache metric-cache` for the same split)"}
    result["by_scene_kind"] = metrics_by_scene_kind(plans, gt, cmd, status, scene_kind_thresholds, truth)
    if render_worst:
        samples = np.concatenate(c.samples)
        groups = scene_groups(gt, cmd, status, scene_kind_thresholds, truth)
        result["render_worst"] = _render_worst(str(render_out), render_worst, cache, samples,
                                               [reader.tokens[i] for i in samples], plans, gt, groups, truth)
    return result


def _render_worst(out: str, n: int, cache: str, samples: np.ndarray, tokens: list[str], plans, gt,
                  groups: dict[str, dict[str, np.ndarray]], truth: WorldTruth | None) -> list[dict]:
    """The model's ``n`` worst samples per scene kind and world event (``scene_groups``' masks), drawn
    (``failure_pictures``)."""
    drawn = {**groups["kinds"], **{f"world {label}": m for label, m in groups.get("world_events", {}).items()}}
    badness, name, subs = failure_pictures.l2_at_4s(plans["model"], gt), "L2@4s [m]", None  # (N,)
    if truth is not None:
        subs = truth.scores["model"]
        if not np.isnan(subs["score"]).any():
            badness, name = 1.0 - subs["score"], "1 - NAVSIM-style score"
    return failure_pictures.render_worst(
        out, n, cache=cache, sample_index=samples, tokens=tokens, plans=plans, gt=gt, groups=drawn,
        badness=badness, badness_name=name, sub_scores=subs,
        metric_cache=truth.metric_cache if truth is not None else None,
        rows=truth.rows if truth is not None else None)


TARGET_MATCH_M = 1e-3
"""How far the metric cache's logged trajectory may be from the cache's target (float32 of the same float64
poses: ~1e-5 m at 40 m) before they count as other samples."""


def world_truth(path: str, tokens: list[str], plans: dict[str, np.ndarray], gt: np.ndarray,
                cfg: DrivingScoreConfig) -> tuple[WorldTruth, dict[str, Any]]:
    """Score ``plans`` of the evaluated samples (their ``tokens``; ``gt`` their (N, 8, 3) targets) against the
    metric cache at ``path``: the WorldTruth for ``metrics_by_scene_kind`` and the report's ``navsim_style``.
    ValueError naming the metric cache when it lacks samples or holds other trajectories for them."""
    mc = read_metric_cache(path)
    rows = mc.positions(tokens)
    missing = [t for t, r in zip(tokens, rows) if r < 0]
    if missing:
        raise ValueError(f"{path}: {len(missing)} of the {len(tokens)} evaluated samples have no metric-cache entry "
                         f"(e.g. token {missing[0]}); make the metric cache from the split this cache was built from")
    diff = np.nan_to_num(mc.arrays["human_trajectory"][rows], nan=np.inf) - gt  # (N, 8, 3)
    diff[..., 2] = wrap_angle(diff[..., 2])
    far = np.abs(diff).max(initial=0.0)
    if far > TARGET_MATCH_M:
        raise ValueError(f"{path}: its logged trajectories differ from the cache's targets by up to {far:.3g} m "
                         "(another data root?); make the metric cache from the logs this cache was built from")
    scores = driving_score.score_plans(plans, mc, rows, cfg)
    labels = mc.arrays["scene_label"][rows] if mc.labels else None
    report = {"available": True, "name": driving_score.SCORE_NAME, "differences": list(driving_score.DIFFERENCES),
              "metric_cache": str(path), "config": cfg.as_dict(),
              "samples_with_map": int(mc.arrays["has_map"][rows].sum()),
              **{name: driving_score.summarize(s) for name, s in scores.items()}}
    return WorldTruth(scores, labels, mc.labels, mc, rows), report


def _training_cache_if_here(info: dict[str, Any]) -> str | None:
    """The cache the checkpoint was trained on (as its run recorded it), if that folder exists here."""
    recorded = info.get("cache")
    return str(recorded) if recorded and Path(str(recorded)).is_dir() else None


def _add_variants(result: dict[str, Any], c: PlansAndTargets, gt, cmd, status, ego_fit, ego_cache,
                  vision_check) -> dict[str, np.ndarray]:
    """The vision-check variants and the ego-status MLP, each with the keys of ``result["model"]``
    (``ego_status``: the world model's decoders, not measured for these: null). Returns their plans by
    result key ((N, P, 3) each; only those reported)."""
    plans: dict[str, np.ndarray] = {}
    if vision_check:
        plans["images_grey"] = np.concatenate(c.grey)
        result["images_grey"] = {**metrics_by_command(plans["images_grey"], gt, cmd), "ego_status": None}
        shuffled = None
        if c.shuffled:
            plans["images_shuffled"] = np.concatenate(c.shuffled)
            shuffled = {**metrics_by_command(plans["images_shuffled"], gt, cmd), "ego_status": None}
        result["images_shuffled"] = shuffled  # null with fewer than 2 samples: no other sample's crops
        m4, s4 = result["model"].get("l2_4s"), (shuffled or {}).get("l2_4s")
        result["vision_reliance"] = vision_reliance(m4, s4) if m4 is not None and s4 is not None else None
    result["ego_mlp"] = None
    if ego_fit is not None:
        plans["ego_mlp"] = pred = ego_baseline.predict(ego_fit, status, cmd)
        result["ego_mlp"] = {**metrics_by_command(pred, gt, cmd), "ego_status": None}
        result["ego_mlp_fit"] = {"cache": str(ego_cache), "num_samples": ego_fit.num_samples,
                                 "final_loss": ego_fit.final_loss, "hidden": ego_baseline.HIDDEN,
                                 "steps": ego_baseline.STEPS}
    return plans


def _vision_line(r: dict[str, Any]) -> str | None:
    """One sentence on how much worse the planner gets without its cameras (None when not checked)."""
    if "images_shuffled" not in r:
        return None
    m4, sh = r["model"].get("l2_4s"), r["images_shuffled"]
    if not sh or not m4 or r.get("vision_reliance") is None:
        return ("vision check: no comparison (fewer than 2 samples, so no other sample's crops to swap in, or an "
                "L2@4s of 0)")
    change = sh["l2_4s"] / m4 - 1
    grey = r["images_grey"]["l2_4s"] / m4 - 1
    word = "worse" if change >= 0 else "better"
    gword = "worse" if grey >= 0 else "better"
    return (f"without its cameras (crops of other samples) the planner's L2@4s is {abs(change):.1%} {word} "
            f"(vision_reliance {r['vision_reliance']:.2f}); with grey crops {abs(grey):.1%} {gword}")


SCENE_KIND_COLUMNS = (("model", "model"), ("constant_velocity", "CV"), ("ego_mlp", "ego MLP"),
                      ("images_grey", "grey"), ("images_shuffled", "others'"))
"""(result key, column title) of the planners in the text report's scene-kind table, in the main table's order."""


def _scene_kind_lines(r: dict[str, Any]) -> list[str]:
    """The text report's scene-kind table: per kind and per command its count and every planner's L2@4s
    (``too few samples`` instead of numbers for a group under ``min_samples``); [] without ``by_scene_kind``."""
    sk = r.get("by_scene_kind")
    if not sk:
        return []
    t = sk["thresholds"]
    cols = [(k, title) for k, title in SCENE_KIND_COLUMNS if r.get(k)]
    lines = [f"scene kinds of the targets, first match of: stopping (< {t['stop_speed_mps']:g} m/s from above), "
             f"starting (rest to >= {t['move_off_speed_mps']:g} m/s), turning (> {t['turn_heading_deg']:g} deg), "
             f"lateral (> {t['lateral_offset_m']:g} m off the arc, heading within {t['settled_heading_deg']:g} "
             "deg), steady",
             f"{'L2@4s [m] by kind':22s}{'n':>6s}" + "".join(f"{title:>10s}" for _, title in cols)]
    groups = [*sk["kinds"].items(), *((f"command {c}", g) for c, g in sk["commands"].items()),
              *((f"world {n}", g) for n, g in (sk.get("world_events") or {}).items())]
    for name, g in groups:
        if g["too_few_samples"]:
            lines.append(f"  {name:20s}{g['num_samples']:6d}  too few samples (< {t['min_samples']})")
        else:
            lines.append(f"  {name:20s}{g['num_samples']:6d}" + "".join(f"{g[k]['l2_4s']:10.3f}" for k, _ in cols))
    return lines


SCORE_COLUMNS = tuple(driving_score.ABBREVIATIONS.items())
"""(sub-score, column title) of the text report's NAVSIM-style score table."""

SCORE_ROWS = (("model", "Latent-WAM"), ("constant_velocity", "constant velocity"), ("ego_mlp", "ego-status MLP"),
              ("images_grey", "model, grey crops"), ("images_shuffled", "model, others' crops"),
              ("human", "logged trajectory"))


def _score_lines(r: dict[str, Any]) -> list[str]:
    """The NAVSIM-style score: its name and what differs from NAVSIM, a row per planner, and the score per
    world event and scene kind ("n/a" where unavailable)."""
    ns = r.get("navsim_style")
    if not ns:
        return []
    if not ns.get("available"):
        return [f"NAVSIM-style score: unavailable ({ns['reason']})"]

    def cell(v):
        return f"{v:7.3f}" if v is not None else f"{'n/a':>7s}"

    lines = [ns["name"], "  differs from NAVSIM's scorer: " + "; ".join(ns["differences"]),
             f"{'':22s}" + "".join(f"{t:>7s}" for _, t in SCORE_COLUMNS)]
    for key, title in SCORE_ROWS:
        if ns.get(key):
            lines.append(f"{title:22s}" + "".join(cell(ns[key][m]) for m, _ in SCORE_COLUMNS))
    if ns["model"]["unavailable"]:
        lines.append(f"  unavailable without world records: {', '.join(ns['model']['unavailable'])}")
    cols = [(k, t) for k, t in SCENE_KIND_COLUMNS if ns.get(k)]
    lines.append(f"{'score by group':22s}{'n':>6s}" + "".join(f"{t:>10s}" for _, t in cols))
    sk = r["by_scene_kind"]
    groups = [*((f"world {n}", g) for n, g in (sk.get("world_events") or {}).items()), *sk["kinds"].items()]
    for name, g in groups:
        if g["too_few_samples"]:
            lines.append(f"  {name:20s}{g['num_samples']:6d}  too few samples")
        else:
            lines.append(f"  {name:20s}{g['num_samples']:6d}" + "".join(
                f"{cell(g[k]['navsim_style']['score']):>10s}" for k, _ in cols))
    return lines


def format_report(r: dict[str, Any]) -> str:
    """The human-readable table printed by ``wam-train eval``."""
    cols = [("l2_1s", "L2@1s"), ("l2_2s", "L2@2s"), ("l2_3s", "L2@3s"), ("l2_4s", "L2@4s"), ("ade", "ADE"),
            ("fde", "FDE"), ("heading_error", "head[rad]")]
    lines = [f"checkpoint {r['checkpoint']} (step {r['step']})",
             f"cache {r['cache']}: {r['num_samples']} samples ({r['subset']})"
             + (f", {r['skipped_without_target']} without a full target skipped"
                if r["skipped_without_target"] else "")]
    head = f"{'':22s}" + "".join(f"{c[1]:>10s}" for c in cols)
    lines.append(head)

    def row(name, m):
        return f"{name:22s}" + "".join(f"{m.get(k, float('nan')):10.3f}" for k, _ in cols)

    lines.append(row("Latent-WAM", r["model"]))
    lines.append(row("constant velocity", r["constant_velocity"]))
    if r.get("ego_mlp"):
        lines.append(row("ego-status MLP", r["ego_mlp"]))
    for name, key in (("model, grey crops", "images_grey"), ("model, others' crops", "images_shuffled")):
        if r.get(key):
            lines.append(row(name, r[key]))
    for c in COMMAND_NAMES:
        if c in r["model"]["per_command"]:
            mm, cc = r["model"]["per_command"][c], r["constant_velocity"]["per_command"][c]
            lines.append(row(f"  {c} (n={mm['num_samples']}) model", mm))
            lines.append(row(f"  {c} (n={mm['num_samples']}) CV", cc))
    lines.extend(_scene_kind_lines(r))
    lines.extend(_score_lines(r))
    ego = r["model"].get("ego_status")
    if ego:
        lines.append(f"ego-status decoders ({ego['num_frames']} future frames): command accuracy "
                     f"{ego['command_accuracy']:.3f}, velocity MAE {ego['velocity_mae']:.3f} m/s, "
                     f"acceleration MAE {ego['acceleration_mae']:.3f} m/s^2")
    m4, c4 = r["model"]["l2_4s"], r["constant_velocity"]["l2_4s"]
    lines.append(f"L2@4s: model {m4:.3f} m vs constant velocity {c4:.3f} m "
                 f"({'better' if m4 < c4 else 'NOT better'}, ratio {m4 / c4 if c4 else float('nan'):.2f})")
    if r.get("ego_mlp"):
        e4 = r["ego_mlp"]["l2_4s"]
        same = r.get("ego_mlp_fit", {}).get("cache") == r["cache"]  # fitted on the samples it is scored on
        lines.append(f"L2@4s: model {m4:.3f} m vs ego-status MLP {e4:.3f} m ({'better' if m4 < e4 else 'NOT better'})"
                     + (" (the MLP was fitted on this cache itself: optimistic)" if same else ""))
    else:
        lines.append("ego-status MLP baseline: not fitted (add --fit-ego-baseline TRAIN_CACHE)")
    vision = _vision_line(r)
    if vision:
        lines.append(vision)
    return "\n".join(lines)


def predict(checkpoint: str, cache: str, *, batch_size: int = 8, device: str | torch.device = "cpu",
            num_workers: int = 0) -> dict[str, np.ndarray]:
    """token -> (8, 3) planned poses for every sample of ``cache`` (the inference path, current frame only)."""
    device = resolve_device(str(device))
    model, experiment, info = load_trained_model(checkpoint, device=device)
    reader = CacheReader(cache, images=False, features=False)
    check_cache_compatible(cache, reader.layout, experiment.model, info.get("trained_on"), reader.attrs)
    tokens = reader.tokens
    loader = _loader(cache, np.arange(len(tokens)), experiment, batch_size, device, num_workers)
    out: dict[str, np.ndarray] = {}
    with torch.no_grad(), Progress(len(tokens), "predict", unit="samples") as bar:
        for batch in loader:
            plan = model.plan(model_batch(batch, experiment, device))["trajectory"].float().cpu().numpy()
            for i, p in zip(batch["sample_index"].tolist(), plan):
                out[tokens[i]] = p
            bar.update(len(plan))
    return out
