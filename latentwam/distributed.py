"""This process's place in a training job: one process, or one rank of a torchrun job (NCCL with one GPU per
rank on CUDA, gloo on CPU), and the few collectives the loop needs."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as tdist

from wamcore.device import resolve_device

from latentwam.errors import TrainingError


@dataclass(frozen=True)
class RankContext:
    """Rank, world size and device of this process; ``owns_group``: it created the process group (and ends it)."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    owns_group: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device_pref: str) -> RankContext:
    """Single process, or one rank of a torchrun job (RANK / WORLD_SIZE / LOCAL_RANK in the environment):
    NCCL with one GPU per rank when CUDA is used, gloo on CPU."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(device_pref, option="train.device")  # an unusable GPU: one line naming the fix
    use_cuda = device.type == "cuda"
    if use_cuda:  # one GPU per rank: local rank r of a node takes cuda:r
        count = torch.cuda.device_count()
        if local >= count:
            raise TrainingError(f"LOCAL_RANK {local} has no GPU of its own: {count} visible; start torchrun with "
                                f"--nproc_per_node {count} or fewer, or set train.device=cpu")
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    owns = False
    if world > 1 and not tdist.is_initialized():
        tdist.init_process_group(backend="nccl" if use_cuda else "gloo",
                                 device_id=device if use_cuda else None)
        owns = True
    return RankContext(rank, world, local, device, owns)


def shutdown_distributed(ranks: RankContext) -> None:
    if ranks.owns_group:
        tdist.destroy_process_group()


def all_gather_objects(obj: Any, ranks: RankContext) -> list[Any]:
    """``obj`` of every rank, in rank order (pickled: small objects only)."""
    if not ranks.enabled:
        return [obj]
    out: list[Any] = [None] * ranks.world_size
    tdist.all_gather_object(out, obj)
    return out


def mean_over_ranks(values: dict[str, float], ranks: RankContext) -> dict[str, float]:
    """Average scalar logs over ranks (one small all-reduce)."""
    if not ranks.enabled or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=ranks.device)
    tdist.all_reduce(t)  # SUM (gloo has no AVG)
    return {k: float(v) / ranks.world_size for k, v in zip(keys, t.tolist())}


def sum_over_ranks(values: list[float], ranks: RankContext) -> list[float]:
    """Element-wise sums over ranks (one small float64 all-reduce)."""
    if not ranks.enabled:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=ranks.device)
    tdist.all_reduce(t)
    return t.tolist()


def barrier(ranks: RankContext) -> None:
    if ranks.enabled:
        tdist.barrier()


def parameter_digest(model: torch.nn.Module) -> str:
    """sha256 over every parameter and buffer, in state-dict order (bitwise replica comparison)."""
    h = hashlib.sha256()
    for name, t in model.state_dict().items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()
