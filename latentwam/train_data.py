"""The data of a run: the cache checked against the model, validation carved out by log, samples without a
full target dropped, every weighted loss term checked to get samples, and this rank's loaders."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from cache.coverage import frame_offset_coverage, read_coverage_arrays, supervision_coverage
from cache.index import read_samples_table
from cache.reader import CacheReader

from latentwam.cache_fit import check_cache_compatible, check_teacher_features, input_record
from latentwam.config import ExperimentConfig
from latentwam.dataset import CacheDataset, build_loader
from latentwam.distributed import RankContext
from latentwam.errors import TrainingError
from latentwam.sampling import EpochSampler, split_by_log, steps_per_epoch

logger = logging.getLogger(__name__)


@dataclass
class TrainData:
    """The run's loaders and how they divide into steps."""

    loader: Any  # DataLoader or SlotLoader of the training samples
    sampler: EpochSampler
    val_loader: Any | None
    train_samples: int
    val_samples: int
    samples_without_target: int
    grad_accum_steps: int
    steps_per_epoch: int
    total_steps: int
    trained_on: dict[str, Any]  # the cache's camera order and preprocessing (compat.input_record)


def load_data(experiment: ExperimentConfig, cache: str, ranks: RankContext, *, planned_steps: int | None = None,
              trained_on: dict[str, Any] | None = None) -> TrainData:
    """Refuse a cache that does not fit the model, carve validation out by log, drop samples without a full
    target, and build this rank's loaders. ``planned_steps``: the resumed checkpoint's total, which must hold."""
    cfg, dcfg, mcfg = experiment.train, experiment.data, experiment.model
    reader = CacheReader(cache, images=False, features=False)
    # A resumed run goes on reading views in the order, and at the preprocessing, it was trained on.
    check_cache_compatible(cache, reader.layout, mcfg, trained_on, reader.attrs)
    check_teacher_features(cache, reader.layout, mcfg, experiment.loss.align_weight)  # --teacher none caches
    if not reader.chunk_checksums and ranks.is_main:
        logger.warning("cache %s is unchecked (schema version %s: no chunk checksums, so damaged bytes cannot be "
                       "detected as they are read); rebuild it to get them", cache, reader.schema_version)
    samples = read_samples_table(cache)
    train_idx, val_idx = split_by_log(samples.log, dcfg, tokens=samples.token)
    # A sample whose log ends before +4 s has no full target (the reader zeroes it): never imitate those.
    has_target = reader.get_batch(np.arange(len(samples.log)))["trajectory_valid"]  # (N,) bool, plan arrays only
    train_idx, val_idx = train_idx[has_target[train_idx]], val_idx[has_target[val_idx]]
    check_supervision(experiment, cache, train_idx, ranks)
    accum = cfg.grad_accum_steps(ranks.world_size)
    per_rank_step = cfg.micro_batch_size * accum
    per_epoch = steps_per_epoch(len(train_idx), ranks.world_size, per_rank_step)
    if per_epoch == 0:
        raise TrainingError(
            f"{cache}: {len(train_idx)} training samples are fewer than one global batch of "
            f"{cfg.global_batch_size}; lower train.global_batch_size (and train.micro_batch_size)")
    total_steps = per_epoch * cfg.epochs if cfg.max_steps is None else min(per_epoch * cfg.epochs, cfg.max_steps)
    if planned_steps is not None and planned_steps != total_steps:
        raise TrainingError(f"--resume: the run now has {total_steps} steps, the checkpoint planned "
                            f"{planned_steps} (has the cache changed?)")
    with_features = mcfg.geometry.mode != "off"
    train_set = CacheDataset(cache, train_idx, features=with_features)
    sampler = EpochSampler(len(train_set), rank=ranks.rank, world_size=ranks.world_size, seed=cfg.seed,
                           epoch_length=per_epoch * per_rank_step)
    loader = build_loader(train_set, sampler, batch_size=cfg.micro_batch_size, cfg=dcfg, device=ranks.device,
                          seed=cfg.seed)
    val_loader = None
    if len(val_idx):
        val_set = CacheDataset(cache, val_idx, features=with_features)
        val_share = list(range(ranks.rank, len(val_set), ranks.world_size))
        val_loader = build_loader(val_set, val_share, batch_size=cfg.micro_batch_size, cfg=dcfg,
                                  device=ranks.device, seed=cfg.seed, drop_last=False)
    return TrainData(loader, sampler, val_loader, len(train_idx), len(val_idx), int((~has_target).sum()), accum,
                     per_epoch, total_steps, input_record(reader.layout, reader.attrs))


def active_terms(experiment: ExperimentConfig) -> dict[str, str]:
    """The loss terms this run computes with a non-zero weight: term -> its weight's config key."""
    loss, mcfg = experiment.loss, experiment.model
    terms = {"traj": ("loss.traj_weight", loss.traj_weight, True),
             "align": ("loss.align_weight", loss.align_weight, mcfg.geometry.mode == "distill"),
             "wm": ("loss.wm_weight", loss.wm_weight, mcfg.world_model.enabled),
             "ego": ("loss.ego_weight", loss.ego_weight, mcfg.world_model.enabled and mcfg.ego.supervision)}
    return {t: key for t, (key, weight, on) in terms.items() if on and weight > 0}


def check_supervision(experiment: ExperimentConfig, cache: str, train_idx: np.ndarray, ranks: RankContext) -> None:
    """Print (main rank) which share of the training samples gets each loss term, and refuse a run in which
    a weighted term would get none (the term would silently be 0), unless train.allow_missing_supervision."""
    arrays = read_coverage_arrays(cache)
    world_model = experiment.model.world_model.enabled
    got = supervision_coverage(arrays, train_idx, world_model=world_model,
                               traj_missing_camera=experiment.loss.traj_missing_camera)
    active = active_terms(experiment)
    if ranks.is_main:
        images = frame_offset_coverage(arrays, train_idx)
        logger.info(f"{len(train_idx)} training samples get " + ", ".join(
            f"L_{t} {got[t]:.1%}" for t in active) + "; frames with images per offset: " + ", ".join(
            f"{int(o):+d} {c['images']:.0%}" for o, c in images.items()))
    empty = [t for t in active if got[t] == 0.0]
    if not empty or experiment.train.allow_missing_supervision:
        return
    names = ", ".join(f"L_{t} ({active[t]} = {_weight(experiment, active[t])})" for t in empty)
    raise TrainingError(
        f"{cache}: no training sample gets {names}: their frames lack images or teacher features (see "
        f"`wam-cache inspect {cache}`); set {' and '.join(active[t] for t in empty)} to 0, fetch the missing "
        "sensor data (future frames come from the full trainval sensor blobs) and rebuild the cache, or "
        "train anyway with --set train.allow_missing_supervision=true")


def _weight(experiment: ExperimentConfig, key: str) -> float:
    return getattr(experiment.loss, key.removeprefix("loss."))
