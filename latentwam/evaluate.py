"""Open-loop evaluation of a trained planner beside NAVSIM's constant-velocity baseline, on the same samples.

Metrics on the (x, y) of the 8 poses at 0.5..4.0 s, in metres, local to the current ego pose:

* ``l2_{1,2,3,4}s``: mean over samples of the displacement at exactly that time (pose 2t - 1). This is the
  point-wise convention; the ST-P3 "average up to t" variant is ``l2_avg_{t}s``.
* ``ade`` (mean over all 8 poses), ``fde`` (the last pose); ``heading_error`` (mean absolute wrapped
  heading difference over all poses, rad) and ``heading_error_4s``.
* ``per_command``: the same per driving command (left, forward, right, unknown) with sample counts.
* For the model, ``ego_status``: accuracy of the world model's ego-status decoders on the future frames it
  predicts (command accuracy, velocity and acceleration mean absolute error), where those frames exist.

The baseline is NAVSIM's ``ConstantVelocityAgent`` (navsim/agents/constant_velocity_agent.py): straight ahead
along x at the current frame's speed |(vx, vy)|, heading 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from cache.index import read_samples_table
from cache.reader import CacheReader
from cache.sample import (ACCELERATION_SLICE, COMMAND_NAMES, COMMAND_SLICE, NUM_TRAJECTORY_POSES, POSE_INTERVAL_S,
                          VELOCITY_SLICE, wrap_angle)
from wamcore.device import resolve_device
from wamcore.progress import Progress

from latentwam.checkpoint import load_trained_model
from latentwam.compat import check_cache_compatible
from latentwam.dataset import CacheDataset, build_loader
from latentwam.sampling import split_by_log

HORIZONS_S = (1, 2, 3, 4)
"""Seconds ahead at which the L2 displacement is reported."""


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
    out = {k: v.to(device) for k, v in batch.items()}
    mcfg = experiment.model
    if mcfg.geometry.mode == "distill" and "features" not in out:
        b, t = out["images"].shape[:2]
        gh, gw = mcfg.encoder.grid_hw
        out["features"] = torch.zeros((), dtype=torch.float16, device=device).expand(
            b, t, mcfg.num_cameras, gh * gw, mcfg.geometry.teacher_feature_dim)
    return out


def evaluate(checkpoint: str, cache: str, *, subset: str = "all", batch_size: int = 8,
             device: str | torch.device = "cpu",
             num_workers: int = 0, ego_status: bool = True) -> dict[str, Any]:
    """Open-loop metrics of the checkpoint's planner and of the constant-velocity baseline on the same
    samples of ``cache`` (JSON-ready dict; see the module docstring for the metrics). ``device``: auto, cpu,
    cuda or cuda:N (wamcore.device)."""
    device = resolve_device(str(device))  # first: a GPU this machine cannot give fails before the checkpoint loads
    model, experiment, info = load_trained_model(checkpoint, device=device)
    if experiment.model.geometry.mode == "concat":
        raise ValueError("evaluating the geometry 'concat' ablation needs teacher features at inference; "
                         "not supported by `wam-train eval`")
    reader = CacheReader(cache, images=False, features=False)
    check_cache_compatible(cache, reader.layout, experiment.model, info.get("trained_on"), reader.attrs)
    indices, subset_desc = _subset_indices(cache, subset, experiment)
    loader = _loader(cache, indices, experiment, batch_size, device, num_workers)
    preds, gts, cmds, cvs = [], [], [], []
    ego = EgoStatusAccumulator()
    use_ego = ego_status and model.ego_decoders is not None
    skipped = 0
    with torch.no_grad(), Progress(len(indices), "eval", unit="samples") as bar:
        for batch in loader:
            valid = batch["trajectory_valid"].numpy().astype(bool)
            b = len(valid)
            batch_d = model_batch(batch, experiment, device)
            plan = model.plan(batch_d)["trajectory"].float().cpu().numpy()  # (B, 8, 3) the inference path
            cur = batch["current_index"].numpy()
            status_now = batch["ego_status"].numpy()[np.arange(b), cur]  # (B, 8)
            preds.append(plan[valid])
            gts.append(batch["trajectory"].numpy()[valid])
            cmds.append(batch["command"].numpy()[valid])
            cvs.append(constant_velocity_trajectory(status_now[valid]))
            skipped += int((~valid).sum())
            if use_ego:
                out = model(batch_d)
                ego.add(out["ego_command_logits"].float().cpu().numpy(), out["ego_velocity"].float().cpu().numpy(),
                        out["ego_acceleration"].float().cpu().numpy(), batch["ego_status"].numpy()[:, 1:],
                        out["world_valid"].cpu().numpy())
            bar.update(b)
    pred, gt, cmd, cv = (np.concatenate(x) for x in (preds, gts, cmds, cvs))
    result: dict[str, Any] = {
        "checkpoint": info["path"],
        "step": info["step"],
        "cache": str(cache),
        "subset": subset_desc,
        "num_samples": int(len(gt)),
        "skipped_without_target": skipped,
        "model": metrics_by_command(pred, gt, cmd),
        "constant_velocity": metrics_by_command(cv, gt, cmd),
    }
    result["model"]["ego_status"] = ego.result() if use_ego else None
    return result


def format_report(r: dict[str, Any]) -> str:
    """The human-readable table printed by ``wam-train eval``."""
    cols = [("l2_1s", "L2@1s"), ("l2_2s", "L2@2s"), ("l2_3s", "L2@3s"), ("l2_4s", "L2@4s"), ("ade", "ADE"),
            ("fde", "FDE"), ("heading_error", "head[rad]")]
    lines = [f"checkpoint {r['checkpoint']} (step {r['step']})",
             f"cache {r['cache']}: {r['num_samples']} samples ({r['subset']})"
             + (f", {r['skipped_without_target']} without a full target skipped" if r["skipped_without_target"] else "")]
    head = f"{'':22s}" + "".join(f"{c[1]:>10s}" for c in cols)
    lines.append(head)

    def row(name, m):
        return f"{name:22s}" + "".join(f"{m.get(k, float('nan')):10.3f}" for k, _ in cols)

    lines.append(row("Latent-WAM", r["model"]))
    lines.append(row("constant velocity", r["constant_velocity"]))
    for c in COMMAND_NAMES:
        if c in r["model"]["per_command"]:
            mm, cc = r["model"]["per_command"][c], r["constant_velocity"]["per_command"][c]
            lines.append(row(f"  {c} (n={mm['num_samples']}) model", mm))
            lines.append(row(f"  {c} (n={mm['num_samples']}) CV", cc))
    ego = r["model"].get("ego_status")
    if ego:
        lines.append(f"ego-status decoders ({ego['num_frames']} future frames): command accuracy "
                     f"{ego['command_accuracy']:.3f}, velocity MAE {ego['velocity_mae']:.3f} m/s, "
                     f"acceleration MAE {ego['acceleration_mae']:.3f} m/s^2")
    m4, c4 = r["model"]["l2_4s"], r["constant_velocity"]["l2_4s"]
    lines.append(f"L2@4s: model {m4:.3f} m vs constant velocity {c4:.3f} m "
                 f"({'better' if m4 < c4 else 'NOT better'}, ratio {m4 / c4 if c4 else float('nan'):.2f})")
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
