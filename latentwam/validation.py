"""Validation during training: the loss terms and the open-loop trajectory metrics on the held-out samples
of all ranks. The metrics are ``latentwam.evaluate.trajectory_metrics``, the function ``wam-train eval``
reports, over the same samples' predictions: the L2@t a user reads during training is the one evaluation
gives."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from latentwam.config import TrainConfig
from latentwam.distributed import RankContext, all_gather_objects, sum_over_ranks
from latentwam.evaluate import trajectory_metrics
from latentwam.losses import LossConfig, compute_losses
from latentwam.model import LatentWAMModel
from latentwam.precision import autocast
from latentwam.prefetch import DevicePrefetcher, copier_for


@torch.no_grad()
def validate(model: LatentWAMModel, loader: Any, loss_cfg: LossConfig, cfg: TrainConfig, ranks: RankContext
             ) -> dict[str, float]:
    """``val/loss``, ``val/loss/<term>`` (sample-weighted means), ``val/<metric>`` for every trajectory
    metric, and ``val/num_samples``, over the first ``train.val_batches`` batches of every rank (all when
    None); {} when there is nothing to validate."""
    was_training = model.training
    model.eval()
    sums: dict[str, float] = {}
    preds: list[np.ndarray] = []
    gts: list[np.ndarray] = []
    for i, batch in enumerate(DevicePrefetcher(iter(loader), copier_for(ranks.device))):
        if cfg.val_batches is not None and i >= cfg.val_batches:
            break
        b = int(batch["images"].shape[0])
        with autocast(cfg, ranks.device):
            outputs = model(batch)
            losses = compute_losses(outputs, batch, loss_cfg)
        for k, v in losses.items():
            name = "val/loss" if k == "total" else f"val/loss/{k}"
            sums[name] = sums.get(name, 0.0) + float(v) * b
        preds.append(outputs["trajectory"].float().cpu().numpy())  # (B, 8, 3)
        gts.append(batch["trajectory"].float().cpu().numpy())  # (B, 8, 3)
    if was_training:
        model.train()
    keys = sorted(sums)
    totals = sum_over_ranks([sums[k] for k in keys], ranks)
    # The validation samples are few (held-out logs): every rank's predictions are gathered and the metric
    # computed over all of them at once, as evaluation does.
    pred = np.concatenate([p for r in all_gather_objects(preds, ranks) for p in r] or [np.zeros((0, 8, 3))])
    gt = np.concatenate([g for r in all_gather_objects(gts, ranks) for g in r] or [np.zeros((0, 8, 3))])
    n = len(pred)
    if n == 0:
        return {}
    metrics = trajectory_metrics(pred, gt)
    return ({k: v / n for k, v in zip(keys, totals)}
            | {f"val/{k}": v for k, v in metrics.items() if k != "num_samples"} | {"val/num_samples": n})
