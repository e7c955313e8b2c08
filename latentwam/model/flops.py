"""FLOPs of a Latent-WAM training step and of planning, counted from the code (``wam-train model-summary --flops``).

The model and its inputs are built on the meta device, so counting the paper-size model takes seconds and no
memory; ``torch.utils.flop_counter.FlopCounterMode`` counts what actually runs:

* ``training``: ``LatentWAM.forward`` + ``compute_losses`` + the backward of the total loss, including the EMA
  target encoder's forward under no_grad (it is part of every step);
* ``planning``: ``LatentWAM.plan_current`` (forward only, no grad).

What is counted: matrix products only (mm, addmm, bmm, baddbmm, convolutions and their backward, the fused
attention kernels), 2 FLOPs per multiply-add, as the model-FLOPs convention of MFU does; elementwise ops,
normalisations and softmax are not. Attention: on the meta device ``scaled_dot_product_attention`` runs its
math decomposition, whose two batched products (Q K^T and A V, 2 * 2 N^2 D per layer forward) FlopCounterMode
counts as ``bmm``, backward included (tests/test_flops.py checks the encoder against an analytic count).
What runs is counted: a forward recomputed under activation checkpointing counts twice (the alignment loss
checkpoints only elementwise work, which is not counted).

Attribution to modules: FlopCounterMode's own module tracker keeps a module "active" in the backward when its
inputs need no gradient (at the paper's config it charged the encoder's whole backward, 2.4 TFLOP, to the
2k-parameter ego encoder as well), and its hooks fail in ``plan_current`` under no_grad.
Here every autograd node created during a module's forward is tagged with that module, and a backward op is
charged to the module of the node the autograd engine is running. Keys of ``*_by_module`` are the model's child
modules (``encoder``, ``target_encoder``, ``geometric_projector``, ``world_model``, ...) that did any FLOPs, and
``other`` for the rest (the losses and LatentWAM's own code), so the entries sum to the total.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import partial
from typing import Any

import torch
from torch import nn
from torch.utils._pytree import tree_flatten
from torch.utils.flop_counter import FlopCounterMode
from torch.utils.module_tracker import ModuleTracker

from latentwam.losses import LossConfig, compute_losses

from .config import ModelConfig
from .latentwam import build_model

OTHER = "other"
_TAG = "latentwam_module"  # key of the module path in an autograd node's metadata
_COUNT_BATCH = 2  # samples per count; every matrix product is linear in the batch (tests/test_flops.py)


@dataclass(frozen=True)
class FlopReport:
    """FLOPs per sample of one training micro-step and of planning, and their split over the model's modules."""

    training_per_sample: float
    planning_per_sample: float
    training_by_module: dict[str, float]
    planning_by_module: dict[str, float]

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _metadata(node: Any) -> dict[str, Any]:
    """An autograd node's metadata dict (a property at run time; torch's Node stub declares it a method)."""
    return node.metadata


def _tag_graph(outputs: Any, name: str, first_seq: int) -> None:
    """Tag the untagged autograd nodes behind ``outputs`` that were created since sequence number ``first_seq``.

    Inner modules exit first and tag their own nodes; the walk still crosses them (their producers may be this
    module's), and stops at nodes older than this module's forward, which belong to its callers."""
    stack: list[Any] = [t.grad_fn for t in tree_flatten(outputs)[0] if isinstance(t, torch.Tensor)]
    seen: set[Any] = set()
    while stack:
        node = stack.pop()
        if node is None or node in seen or node._sequence_nr() < first_seq:
            continue
        seen.add(node)
        _metadata(node).setdefault(_TAG, name)
        stack.extend(fn for fn, _ in node.next_functions)


class _NodeModuleTracker(ModuleTracker):
    """Which module an op belongs to: in forward the innermost running module of ``root``, in backward the module
    whose forward created the autograd node being run (paths as in ``root.named_modules()``, "" for none).

    A ModuleTracker so that it can take the place of FlopCounterMode's own (see the module docstring)."""

    def __init__(self, root: nn.Module) -> None:
        super().__init__()
        self._root = root
        self._stack: list[tuple[str, int]] = []  # (module path, first autograd sequence number of its forward)
        self._hooks: list[Any] = []

    def __enter__(self) -> _NodeModuleTracker:
        for name, module in self._root.named_modules():
            self._hooks.append(module.register_forward_pre_hook(partial(self._enter_module, name)))
            self._hooks.append(module.register_forward_hook(partial(self._exit_module, name), always_call=True))
        return self

    def __exit__(self, *args: Any) -> None:
        for hook in self._hooks:
            hook.remove()
        self._hooks.clear()

    def _enter_module(self, name: str, module: nn.Module, args: Any) -> None:
        self._stack.append((name, torch._C._autograd._get_sequence_nr()))

    def _exit_module(self, name: str, module: nn.Module, args: Any, output: Any) -> None:
        _, first_seq = self._stack.pop()
        _tag_graph(output, name, first_seq)

    def charged_path(self) -> str:
        node = torch._C._current_autograd_node()
        if node is not None:
            return str(_metadata(node).get(_TAG, ""))
        return self._stack[-1][0] if self._stack else ""


class _ModuleFlopCounter(FlopCounterMode):
    """FlopCounterMode whose counts are keyed by the module paths of ``_NodeModuleTracker`` and ``Global``."""

    def __init__(self, root: nn.Module) -> None:
        super().__init__(display=False)
        self.tracker = _NodeModuleTracker(root)
        self.mod_tracker = self.tracker  # entered and left by FlopCounterMode with its dispatch mode

    def _count_flops(self, func_packet, out, args, kwargs):  # FlopCounterMode's hook for every dispatched op
        if func_packet in self.flop_registry:
            flops = self.flop_registry[func_packet](*args, **kwargs, out_val=out)
            charged = self.tracker.charged_path()
            path = charged.split(".") if charged else []
            for key in ["Global"] + [".".join(path[: i + 1]) for i in range(len(path))]:
                self.flop_counts[key][func_packet] += flops
        return out


def _by_module(counter: _ModuleFlopCounter, model: nn.Module, batch: int) -> tuple[float, dict[str, float]]:
    """(total, {child module: FLOPs, ..., other}) per sample, children in the model's order, zeros left out."""
    counts = {k: sum(v.values()) for k, v in counter.get_flop_counts().items()}
    total = counts.get("Global", 0)
    out = {name: counts[name] / batch for name, _ in model.named_children() if counts.get(name, 0) > 0}
    rest = total - sum(counts.get(name, 0) for name, _ in model.named_children())
    if rest > 0:
        out[OTHER] = rest / batch
    return total / batch, out


def training_batch(config: ModelConfig, batch: int, device: str | torch.device = "meta") -> dict[str, torch.Tensor]:
    """A training batch with the shapes and dtypes of ``cache.reader.CacheReader.get_batch`` (no values on meta:
    ``forward`` and ``compute_losses`` read none)."""
    t, m = config.num_frames, config.num_cameras
    h, w = config.encoder.crop_hw
    gh, gw = config.encoder.grid_hw

    def empty(*shape: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        return torch.empty(shape, dtype=dtype, device=device)

    return {
        "images": empty(batch, t, m, h, w, 3, dtype=torch.uint8),
        "features": empty(batch, t, m, gh * gw, config.geometry.teacher_feature_dim, dtype=torch.float16),
        "ego_status": empty(batch, t, config.ego.status_dim),
        "frame_mask": torch.ones(batch, t, dtype=torch.bool, device=device),
        "ego_valid": torch.ones(batch, t, dtype=torch.bool, device=device),
        "command": torch.zeros(batch, dtype=torch.long, device=device),
        "current_index": torch.full((batch,), config.current_index, dtype=torch.long, device=device),
        "trajectory": empty(batch, config.trajectory.num_poses, 3),
        "trajectory_valid": torch.ones(batch, dtype=torch.bool, device=device),
    }


def count_training(model_config: ModelConfig, loss_config: LossConfig | None = None,
                   batch: int = _COUNT_BATCH) -> tuple[float, dict[str, float]]:
    """FLOPs per sample of forward + losses + backward at micro-batch ``batch``, total and by module."""
    model = build_model(model_config, device="meta").train()
    inputs = training_batch(model_config, batch)
    with _ModuleFlopCounter(model) as counter:
        outputs = model(inputs)
        compute_losses(outputs, inputs, loss_config or LossConfig())["total"].backward()
    return _by_module(counter, model, batch)


def count_planning(model_config: ModelConfig, batch: int = _COUNT_BATCH) -> tuple[float, dict[str, float]]:
    """FLOPs per planned sample of ``plan_current`` (current frame's views + ego status + command), by module."""
    model = build_model(model_config, device="meta").eval()
    m, (h, w) = model_config.num_cameras, model_config.encoder.crop_hw
    images = torch.empty(batch, m, h, w, 3, dtype=torch.uint8, device="meta")
    ego = torch.empty(batch, model_config.ego.status_dim, device="meta")
    command = torch.zeros(batch, dtype=torch.long, device="meta")
    with torch.no_grad(), _ModuleFlopCounter(model) as counter:
        model.plan_current(images, ego, command)
    return _by_module(counter, model, batch)


def flop_report(model_config: ModelConfig, loss_config: LossConfig | None = None) -> FlopReport:
    """Training and planning FLOPs per sample of the model ``model_config`` describes (meta device: seconds)."""
    train_total, train_parts = count_training(model_config, loss_config)
    plan_total, plan_parts = count_planning(model_config)
    return FlopReport(train_total, plan_total, train_parts, plan_parts)


def training_flops_per_sample(model_config: ModelConfig, loss_config: LossConfig | None = None) -> float:
    """FLOPs of one training sample (forward + losses + backward + EMA target forward), for MFU."""
    return count_training(model_config, loss_config)[0]


def _scaled(flops: float) -> str:
    for unit, scale in (("TFLOP", 1e12), ("GFLOP", 1e9), ("MFLOP", 1e6), ("kFLOP", 1e3)):
        if flops >= scale:
            return f"{flops / scale:.3f} {unit}"
    return f"{flops:.0f} FLOP"


def format_flops(report: FlopReport) -> str:
    """Table of FLOPs per sample by module: training step and planning, each with its share of the total."""
    names = list(report.training_by_module)
    names += [n for n in report.planning_by_module if n not in names]
    width = max(len(n) for n in [*names, "module"])
    lines = [f"{'module':<{width}}  {'training/sample':>16}  {'share':>6}  {'planning/sample':>16}  {'share':>6}"]

    def cells(value: float | None, total: float) -> str:
        if value is None:
            return f"{'-':>16}  {'':>6}"
        return f"{_scaled(value):>16}  {100 * value / total:>5.1f}%"

    for name in names:
        lines.append(f"{name:<{width}}  {cells(report.training_by_module.get(name), report.training_per_sample)}  "
                     f"{cells(report.planning_by_module.get(name), report.planning_per_sample)}".rstrip())
    lines.append(f"{'total':<{width}}  {cells(report.training_per_sample, report.training_per_sample)}  "
                 f"{cells(report.planning_per_sample, report.planning_per_sample)}")
    return "\n".join(lines)
