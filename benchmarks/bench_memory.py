"""Peak memory of one Latent-WAM training micro-batch at the paper's shapes, measured without a GPU.

One micro-step as the trainer runs it (forward and ``compute_losses`` under bf16 autocast, backward of the total
loss) of the configured model (configs/paper.yaml, micro-batch ``train.micro_batch_size`` = 16, or --batch) runs
under FakeTensorMode: every tensor has its shape, dtype and device but no data, so nothing is computed or
allocated (seconds, a few hundred MB of host memory). A TorchDispatchMode counts the bytes of every live tensor
storage (a storage leaves the count when torch frees it: weakref finalizer) and saved_tensors_hooks record what
autograd keeps for the backward, by storage (views of one storage count once), module and dtype.

Autocast: CPU autocast with bf16, not CUDA's. On a CPU-only torch, fake CUDA tensors cannot run autograd (the
gradient accumulator asks for a CUDA device guard) and ``torch.autocast("cuda")`` turns itself off. CPU autocast
casts the ops that hold the memory here to bf16 as CUDA's does (linear, matmul, convolution,
scaled_dot_product_attention, whose fused CPU kernel saves q, k, v, out and the log-sum-exp, as CUDA's flash and
efficient kernels do: no N x N matrix); it differs in the ops CUDA runs in fp32 (layer_norm, softmax, ...),
which here run in their input's dtype. Not counted: the CUDA caching allocator's rounding and fragmentation,
cuBLAS/cuDNN workspaces, the CUDA context. The AdamW state (2 fp32 tensors per trainable parameter, allocated
at the first optimiser step) is reported, not allocated.

    .venv/bin/python benchmarks/bench_memory.py                          # paper config, micro-batch 16
    .venv/bin/python benchmarks/bench_memory.py --batch 8 --json mem.json
    .venv/bin/python benchmarks/bench_memory.py --config configs/demo.yaml --batch 2 --set model.encoder.depth=4

The code measured is the ``latentwam`` that Python imports (PYTHONPATH=<checkout> measures another checkout);
the JSON's ``code`` says which.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
import weakref
from contextlib import ExitStack, nullcontext
from dataclasses import dataclass
from functools import partial
from itertools import chain
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.append(str(REPO))  # appended: a PYTHONPATH checkout (or the installed package) is imported first

import torch
from torch import nn
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.utils._pytree import tree_flatten
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.weak import WeakIdKeyDictionary

import latentwam
from latentwam.config import ExperimentConfig, load_experiment
from latentwam.losses import compute_losses
from latentwam.model import LatentWAM, build_model
from latentwam.model.config import ModelConfig

KINDS = ("parameters", "inputs", "activations", "backward", "gradients")
MB = 1e6


@dataclass
class _Storage:
    nbytes: int
    kind: str


class LiveBytes(TorchDispatchMode):
    """Bytes of the live tensor storages by kind: ``parameters`` (and buffers), ``inputs`` (the batch),
    ``activations`` (created in the forward), ``backward`` (created in the backward: gradients of activations,
    recomputation), ``gradients`` (parameters' .grad); the peak of their sum and the split at that moment."""

    def __init__(self) -> None:
        super().__init__()
        self._storages: WeakIdKeyDictionary = WeakIdKeyDictionary()
        self.live = dict.fromkeys(KINDS, 0)
        self.phase = "activations"
        self.peak_total = 0
        self.peak = dict(self.live)
        self.peak_phase = "forward"

    def track(self, t: torch.Tensor, kind: str) -> _Storage:
        st = t.untyped_storage()
        rec = self._storages.get(st)
        if rec is None:
            rec = self._storages[st] = _Storage(st.nbytes(), kind)
            weakref.finalize(st, self._free, rec)
            self.live[kind] += rec.nbytes
            self._update_peak()
        return rec

    def retag(self, t: torch.Tensor, kind: str) -> None:
        rec = self.track(t, kind)
        self.live[rec.kind] -= rec.nbytes
        self.live[kind] += rec.nbytes
        rec.kind = kind

    def _free(self, rec: _Storage) -> None:
        self.live[rec.kind] -= rec.nbytes

    def _update_peak(self) -> None:
        total = sum(self.live.values())
        if total > self.peak_total:
            self.peak_total, self.peak = total, dict(self.live)
            self.peak_phase = "forward" if self.phase == "activations" else "backward"

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        # An input check that reads a value (older code's current_index check) cannot see a fake tensor's data:
        # the batch is valid by construction, so a boolean read answers True; any other host read still fails.
        if func is torch.ops.aten._local_scalar_dense.default and args[0].dtype == torch.bool:
            return True
        out = func(*args, **(kwargs or {}))
        for t in tree_flatten(out)[0]:
            if isinstance(t, torch.Tensor):
                self.track(t, self.phase)
        return out


class ModulePath:
    """The path (``named_modules``) of the innermost module of ``root`` whose forward is running; ``losses``
    outside the model's forward."""

    def __init__(self, root: nn.Module) -> None:
        self._root = root
        self._stack: list[str] = []
        self._hooks: list[Any] = []

    def __enter__(self) -> ModulePath:
        for name, module in self._root.named_modules():
            self._hooks.append(module.register_forward_pre_hook(partial(self._enter, name)))
            self._hooks.append(module.register_forward_hook(self._exit, always_call=True))
        return self

    def _enter(self, name: str, module: nn.Module, args: Any) -> None:
        self._stack.append(name)

    def _exit(self, module: nn.Module, args: Any, output: Any) -> None:  # returns None: the output is kept
        self._stack.pop()

    def __exit__(self, *exc: Any) -> None:
        for hook in self._hooks:
            hook.remove()

    @property
    def current(self) -> str:
        if not self._stack:
            return "losses"
        return self._stack[-1] or "LatentWAM"


@dataclass
class _Saved:
    shape: tuple[int, ...]
    dtype: str
    nbytes: int
    module: str
    saves: int = 0


class SavedLog:
    """What autograd saves for the backward, one record per storage; parameters and buffers (saved by
    reference, no extra bytes) are only counted. Keeps no tensor alive: records hold shapes, not tensors."""

    def __init__(self, model: nn.Module, where: ModulePath) -> None:
        self._where = where
        self._params: WeakIdKeyDictionary = WeakIdKeyDictionary()
        for p in chain(model.parameters(), model.buffers()):
            self._params[p.untyped_storage()] = True
        self._by_storage: WeakIdKeyDictionary = WeakIdKeyDictionary()
        self.records: list[_Saved] = []
        self.parameter_saves = 0

    def pack(self, t: torch.Tensor) -> torch.Tensor:
        st = t.untyped_storage()
        if st in self._params:
            self.parameter_saves += 1
            return t
        rec = self._by_storage.get(st)
        if rec is None:
            rec = self._by_storage[st] = _Saved(tuple(t.shape), str(t.dtype).removeprefix("torch."), st.nbytes(),
                                                self._where.current)
            self.records.append(rec)
        rec.saves += 1
        return t

    def summary(self, top: int) -> dict[str, Any]:
        by_module: dict[str, int] = {}
        by_dtype: dict[str, int] = {}
        for r in self.records:
            key = r.module.split(".")[0]
            by_module[key] = by_module.get(key, 0) + r.nbytes
            by_dtype[r.dtype] = by_dtype.get(r.dtype, 0) + r.nbytes
        largest = sorted(self.records, key=lambda r: -r.nbytes)[:top]
        groups: dict[tuple[str, tuple[int, ...], str], list[int]] = {}  # the same tensor of every block, together
        for r in self.records:
            group = groups.setdefault((re.sub(r"\.\d+(?=\.|$)", ".*", r.module), r.shape, r.dtype), [0, 0])
            group[0] += 1
            group[1] += r.nbytes
        largest_groups = sorted(groups.items(), key=lambda kv: -kv[1][1])[:top]
        return {
            "saved_for_backward_bytes": sum(r.nbytes for r in self.records),
            "saved_storages": len(self.records),
            "saved_parameter_refs": self.parameter_saves,
            "saved_by_module": dict(sorted(by_module.items(), key=lambda kv: -kv[1])),
            "saved_by_dtype": dict(sorted(by_dtype.items(), key=lambda kv: -kv[1])),
            "top_saved": [{"shape": list(r.shape), "dtype": r.dtype, "bytes": r.nbytes, "module": r.module,
                           "saves": r.saves} for r in largest],
            "top_saved_groups": [{"module": m, "shape": list(shape), "dtype": dtype, "count": n, "bytes": b}
                                 for (m, shape, dtype), (n, b) in largest_groups],
        }


def fake_batch(config: ModelConfig, b: int) -> dict[str, torch.Tensor]:
    """A training batch of ``cache.reader.CacheReader.get_batch``'s shapes and dtypes (in the active fake mode)."""
    t, m = config.num_frames, config.num_cameras
    h, w = config.encoder.crop_hw
    gh, gw = config.encoder.grid_hw
    return {
        "images": torch.empty(b, t, m, h, w, 3, dtype=torch.uint8),
        "features": torch.empty(b, t, m, gh * gw, config.geometry.teacher_feature_dim, dtype=torch.float16),
        "ego_status": torch.empty(b, t, config.ego.status_dim),
        "frame_mask": torch.ones(b, t, dtype=torch.bool),
        "ego_valid": torch.ones(b, t, dtype=torch.bool),
        "command": torch.zeros(b, dtype=torch.long),
        "current_index": torch.full((b,), config.current_index, dtype=torch.long),
        "trajectory": torch.empty(b, config.trajectory.num_poses, 3),
        "trajectory_valid": torch.ones(b, dtype=torch.bool),
    }


def _probe_residual_dtype(model: LatentWAM, found: list[str]) -> Any:
    """The dtype of the online encoder's first ViT block output (its residual stream), the first time it runs."""
    def record(module: nn.Module, args: Any, out: torch.Tensor) -> None:
        found.append(str(out.dtype).removeprefix("torch."))

    return model.encoder.backbone.blocks[0].register_forward_hook(record)


def measure(experiment: ExperimentConfig, batch: int, precision: str, top: int = 10) -> dict[str, Any]:
    """Run one fake micro-step and return the memory report (bytes)."""
    cfg = experiment.model
    model = build_model(cfg, device="meta").train()
    residual: list[str] = []
    with FakeTensorMode(allow_non_fake_inputs=True):
        model.to_empty(device="cpu")
        inputs = fake_batch(cfg, batch)
        tracker = LiveBytes()
        for t in chain(model.parameters(), model.buffers()):
            tracker.track(t, "parameters")
        for t in inputs.values():
            tracker.track(t, "inputs")
        trainable = [p for p in model.parameters() if p.requires_grad]
        for p in trainable:
            p.register_post_accumulate_grad_hook(lambda p: tracker.retag(p.grad, "gradients"))
        autocast = torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bf16" else nullcontext()
        with ExitStack() as stack:
            where = stack.enter_context(ModulePath(model))
            saved = SavedLog(model, where)
            stack.enter_context(tracker)
            hook = _probe_residual_dtype(model, residual)
            with torch.autograd.graph.saved_tensors_hooks(saved.pack, lambda t: t), autocast:
                outputs = model(inputs)
                losses = compute_losses(outputs, inputs, experiment.loss)
            hook.remove()
            end_of_forward = dict(tracker.live)
            tracker.phase = "backward"
            losses["total"].backward()
        grads = sum(p.grad.untyped_storage().nbytes() for p in trainable if p.grad is not None)
        del outputs, losses
    return _report(tracker, saved, end_of_forward, grads, sum(p.numel() for p in trainable), residual, top)


def _report(tracker: LiveBytes, saved: SavedLog, end_of_forward: dict[str, int], grads: int, trainable: int,
            residual: list[str], top: int) -> dict[str, Any]:
    peak = tracker.peak
    optimizer = 2 * 4 * trainable  # AdamW exp_avg + exp_avg_sq, fp32
    return {
        "parameters_bytes": peak["parameters"],
        "gradients_bytes": grads,
        "parameters_and_gradients_bytes": peak["parameters"] + grads,
        "inputs_bytes": peak["inputs"],
        "peak_total_bytes": tracker.peak_total,
        "peak_phase": tracker.peak_phase,
        "peak_by_kind": peak,
        "peak_activations_bytes": peak["activations"] + peak["backward"],
        "end_of_forward_activations_bytes": end_of_forward["activations"],
        "optimizer_state_bytes": optimizer,
        # A step after the first holds the AdamW state, and with accumulation the gradients, through the forward.
        "steady_state_peak_bytes": tracker.peak_total + optimizer + grads - peak["gradients"],
        "encoder_residual_dtype": residual[0] if residual else None,
        **saved.summary(top),
    }


def _code_location() -> dict[str, str]:
    root = Path(latentwam.__file__).resolve().parents[1]
    r = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return {"path": str(root), "commit": r.stdout.strip() or "unknown", "modified": str(bool(dirty)).lower()}


def print_report(res: dict[str, Any]) -> None:
    rows = [("parameters + buffers", res["parameters_bytes"]), ("gradients (after backward)", res["gradients_bytes"]),
            ("batch inputs", res["inputs_bytes"]), ("peak total", res["peak_total_bytes"]),
            ("peak activations (peak - params - grads - inputs)", res["peak_activations_bytes"]),
            ("live activations at the end of the forward", res["end_of_forward_activations_bytes"]),
            ("saved for backward (unique storages)", res["saved_for_backward_bytes"]),
            ("AdamW state (not allocated here)", res["optimizer_state_bytes"]),
            ("steady-state peak (+ AdamW state, grads held)", res["steady_state_peak_bytes"])]
    print(f"{res['config']} micro-batch {res['batch']}, {res['precision']} ({res['autocast']}), code {res['code']}")
    print(f"peak in the {res['peak_phase']}; encoder residual stream {res['encoder_residual_dtype']}\n")
    print("| quantity | MB |\n|---|---:|")
    for name, value in rows:
        print(f"| {name} | {value / MB:,.0f} |")
    print("\n| saved by module | MB |\n|---|---:|")
    for name, value in res["saved_by_module"].items():
        print(f"| {name} | {value / MB:,.0f} |")
    print(f"\nsaved by dtype: {', '.join(f'{k} {v / MB:,.0f} MB' for k, v in res['saved_by_dtype'].items())}")
    print("\n| largest saved tensors (shape of the first saved view) | dtype | MB | module | saves |")
    print("|---|---|---:|---|---:|")
    for r in res["top_saved"]:
        print(f"| {tuple(r['shape'])} | {r['dtype']} | {r['bytes'] / MB:,.1f} | {r['module']} | {r['saves']} |")
    print("\n| largest groups of saved tensors | shape | dtype | count | MB |\n|---|---|---|---:|---:|")
    for g in res["top_saved_groups"]:
        print(f"| {g['module']} | {tuple(g['shape'])} | {g['dtype']} | {g['count']} | {g['bytes'] / MB:,.0f} |")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "paper.yaml", help="experiment YAML")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="config override (repeatable), e.g. model.encoder.depth=4")
    ap.add_argument("--batch", type=int, help="micro-batch (default: the config's train.micro_batch_size)")
    ap.add_argument("--precision", choices=("bf16", "fp32"), default="bf16", help="bf16: CPU autocast (see above)")
    ap.add_argument("--top", type=int, default=10, help="largest saved tensors to list")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)
    if args.batch is not None and args.batch < 1:
        ap.error(f"--batch must be >= 1, got {args.batch}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    experiment = load_experiment(args.config, args.overrides)
    batch = args.batch or experiment.train.micro_batch_size
    t0 = time.perf_counter()
    res = {"config": str(args.config), "overrides": args.overrides, "batch": batch, "precision": args.precision,
           "autocast": "torch.autocast('cpu', bfloat16) on fake CPU tensors" if args.precision == "bf16" else "none",
           "torch": torch.__version__, "code": _code_location()}
    res.update(measure(experiment, batch, args.precision, args.top))
    res["seconds"] = round(time.perf_counter() - t0, 1)
    print_report(res)
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
