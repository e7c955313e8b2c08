"""Which samples each rank trains on, and in which order: the train/validation split by log and the per-rank,
resumable epoch sampler.

* ``EpochSampler`` gives each rank a disjoint share of one permutation per epoch (seed + epoch), and can
  start mid-epoch: the trainer saves (epoch, position) in the checkpoint and a resumed run continues with
  exactly the samples the interrupted one would have read next.
* Validation is carved out of the training cache by log, as NAVSIM carves its validation logs out of
  navtrain: listed log names, a NAVSIM split or scene-filter YAML, or a deterministic fraction of the logs.
"""

from __future__ import annotations

import hashlib
from typing import Iterator, Sequence

import numpy as np
from torch.utils.data import Sampler

from wamcore.config import ConfigError
from wamcore.scene_filter import SceneFilterError, load_scene_filter, resolve_split

from latentwam.config import DataConfig


class EpochSampler(Sampler[int]):
    """This rank's share of a per-epoch permutation of ``num_samples`` indices, resumable mid-epoch.

    Epoch e draws one permutation with seed (seed, e) (identity when ``shuffle`` is off), cuts it to
    ``epoch_length * world_size`` (every rank gets the same count, so DDP steps stay in lock-step), and
    gives rank r the slice ``[r::world_size]``: the ranks' shares are disjoint. Iteration starts at
    ``position`` (samples of this epoch already consumed by the trainer).
    """

    def __init__(self, num_samples: int, *, rank: int = 0, world_size: int = 1, seed: int = 0,
                 shuffle: bool = True, epoch_length: int | None = None):
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} not in [0, {world_size})")
        per_rank = num_samples // world_size
        if epoch_length is None:
            epoch_length = per_rank
        if epoch_length > per_rank:
            raise ValueError(f"epoch_length {epoch_length} exceeds the {per_rank} samples per rank")
        self.num_samples, self.rank, self.world_size = num_samples, rank, world_size
        self.seed, self.shuffle, self.epoch_length = seed, shuffle, epoch_length
        self.epoch = 0
        self.position = 0

    def epoch_indices(self, epoch: int) -> np.ndarray:
        if self.shuffle:
            order = np.random.default_rng([self.seed, epoch]).permutation(self.num_samples)
        else:
            order = np.arange(self.num_samples)
        return order[: self.epoch_length * self.world_size][self.rank :: self.world_size]

    def set_state(self, epoch: int, position: int) -> None:
        if not 0 <= position <= self.epoch_length:
            raise ValueError(f"sampler position {position} not in [0, {self.epoch_length}]")
        self.epoch, self.position = epoch, position

    def __iter__(self) -> Iterator[int]:
        return iter(self.epoch_indices(self.epoch)[self.position :].tolist())

    def __len__(self) -> int:
        return self.epoch_length - self.position


def split_by_log(logs: Sequence[str], cfg: DataConfig, *, tokens: Sequence[str] | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) sample indices given each sample's log name (and token); validation logs never enter
    training, because neighbouring samples of one log share frames.

    The held-out logs are ``data.val_logs``, a deterministic ``data.val_fraction`` of the logs, or the
    ``log_names`` of the scene filter of ``data.val_split`` / ``data.val_scene_filter``. Of a scene filter
    only ``log_names`` and ``tokens`` are used, as NAVSIM applies them: validation is the samples whose log
    is listed and, if ``tokens`` is listed too, whose token is listed (the other samples of those logs are
    in neither set). A filter that lists tokens but no logs holds out every log holding a listed token and
    validates on exactly the listed tokens. Its windowing fields (frame counts, frame_interval, has_route,
    max_scenes) describe how scenes are cut from logs, which the cache build already did; they are ignored.
    ``tokens`` (the samples' tokens) is needed when the filter lists tokens.
    """
    log_list = [str(log) for log in logs]
    unique = sorted(set(log_list))
    val_tokens: set[str] | None = None
    if cfg.val_logs:
        val = set(cfg.val_logs) & set(unique)
        if not val:
            raise ConfigError(f"none of the {len(cfg.val_logs)} val_logs is in the cache (its logs: "
                              f"{unique[:5]}{'...' if len(unique) > 5 else ''})", key="data.val_logs")
    elif cfg.val_fraction > 0:
        ranked = sorted(unique, key=lambda s: hashlib.sha256(s.encode()).hexdigest())
        n_val = max(1, round(cfg.val_fraction * len(unique)))
        if n_val >= len(unique):
            raise ConfigError(f"val_fraction {cfg.val_fraction} leaves no training log out of {len(unique)}",
                              key="data.val_fraction")
        val = set(ranked[:n_val])
    elif cfg.val_split is not None or cfg.val_scene_filter is not None:
        val, val_tokens = _held_out_by_filter(log_list, tokens, cfg)
    else:
        val = set()
    in_val_log = np.array([log in val for log in log_list], dtype=np.bool_)
    is_val = in_val_log
    if val_tokens is not None:
        assert tokens is not None  # _held_out_by_filter refuses a token filter without the tokens
        is_val = in_val_log & np.array([t in val_tokens for t in tokens], dtype=np.bool_)
    return np.flatnonzero(np.logical_not(in_val_log)), np.flatnonzero(is_val)


def _held_out_by_filter(logs: list[str], tokens: Sequence[str] | None, cfg: DataConfig
                        ) -> tuple[set[str], set[str] | None]:
    """(held-out logs, validation tokens or None) of data.val_split / data.val_scene_filter on this cache."""
    key = "data.val_split" if cfg.val_split is not None else "data.val_scene_filter"
    try:
        if cfg.val_split is not None:
            where = f"split {cfg.val_split!r}"
            _, scene_filter = resolve_split(cfg.val_split, hint="or give data.val_scene_filter a scene-filter YAML")
        else:
            where = str(cfg.val_scene_filter)
            assert cfg.val_scene_filter is not None  # one of the two is set (the caller checks)
            scene_filter = load_scene_filter(cfg.val_scene_filter)
    except SceneFilterError as exc:
        raise ConfigError(str(exc), key=key) from exc
    unique = sorted(set(logs))
    shown = f"{unique[:5]}{'...' if len(unique) > 5 else ''}"
    listed_tokens = set(scene_filter.tokens) if scene_filter.tokens else None
    if listed_tokens is not None and tokens is None:
        raise TypeError("split_by_log needs the samples' tokens: the validation scene filter lists tokens")
    if scene_filter.log_names:
        val = set(scene_filter.log_names) & set(unique)
        if not val:
            raise ConfigError(f"{where}: none of its {len(scene_filter.log_names)} log_names is in the cache "
                              f"(its logs: {shown})", key=key)
    elif listed_tokens is not None:
        assert tokens is not None  # checked above
        val = {log for log, token in zip(logs, tokens) if token in listed_tokens}
        if not val:
            raise ConfigError(f"{where}: none of its {len(listed_tokens)} tokens is a sample of the cache", key=key)
    else:
        raise ConfigError(f"{where}: the scene filter lists no log_names and no tokens, so it names no "
                          "validation logs", key=key)
    return val, listed_tokens


def steps_per_epoch(num_train_samples: int, world_size: int, samples_per_rank_step: int) -> int:
    """Optimiser steps per epoch when each rank consumes ``samples_per_rank_step`` samples per step."""
    return (num_train_samples // world_size) // samples_per_rank_step


__all__ = ["EpochSampler", "split_by_log", "steps_per_epoch"]
