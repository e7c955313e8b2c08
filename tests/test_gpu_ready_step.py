"""The training step is ready for a GPU, proven on the CPU: no host reads of tensors inside a step but the one
non-finite check of a non-fused optimiser (none with the fused one), the prefetcher's slot rule, a forward +
loss that traces as one graph, a bf16 residual stream under autocast, and a non-finite gradient that stops the
run before any checkpoint holds it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode

from _trainer_cache import FAST
from latentwam.config import load_experiment
from latentwam.dataset import CacheDataset, build_loader
from latentwam.losses import compute_losses
from latentwam.model import build_model
from latentwam.prefetch import DevicePrefetcher
from latentwam.train import TrainingError, init_distributed, run, setup, start_batches, train_step

REPO = Path(__file__).resolve().parents[1]

# Tensor methods that hand a tensor's values to the host: on a GPU each one waits for the queued work.
HOST_READS = frozenset({"item", "__bool__", "__float__", "__int__", "__index__", "tolist", "numpy", "cpu",
                        "__array__", "__format__", "__repr__"})


class HostReadCounter(TorchFunctionMode):
    """Counts (and names) the host reads of tensor values made while it is active, except reads of the tensors
    in ``host_resident`` (ids): the foreach AdamW's step counters, which torch keeps on the host also when the
    parameters are on a GPU (reading them waits for nothing)."""

    def __init__(self, host_resident: set[int]) -> None:
        super().__init__()
        self.host_resident = host_resident
        self.reads: list[str] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        name = getattr(func, "__name__", "")
        if name in HOST_READS and not (args and id(args[0]) in self.host_resident):
            self.reads.append(name)
        return func(*args, **(kwargs or {}))


def _experiment(test_logs, *extra):
    return load_experiment(REPO / "configs/demo.yaml",
                           [*FAST, f"data.val_logs={json.dumps(test_logs)}", "train.max_steps=6", *extra])


def _reads_per_step(trainer_cache, out: Path, *extra: str) -> list[list[str]]:
    """Host reads during the real train_step's non-logging optimiser steps 2 and 3 (step 1 warms up; step 4
    starts the next epoch, whose DataLoader iterator draws its workers' seed as a CPU tensor)."""
    path, _, test_logs = trainer_cache
    experiment = _experiment(test_logs, "train.log_every=1000", *extra)
    ts = setup(experiment, str(path), out, init_distributed("cpu"), resume=False)
    ts.batches = start_batches(ts)
    train_step(ts)
    reads = []
    for _ in range(2):
        steps = {id(state["step"]) for state in ts.optimizer.state.values() if not state["step"].is_cuda}
        with HostReadCounter(steps) as counter:
            train_step(ts)
        reads.append(counter.reads)
    return reads


@pytest.mark.slow
def test_a_training_step_reads_nothing_on_the_host_but_the_non_finite_check(trainer_cache, tmp_path):
    """Non-logging optimiser steps of the real train_step with gradient accumulation (2 micro-steps): the
    foreach AdamW of the CPU needs one read (is the gradient norm finite?), the fused AdamW none (it skips a
    non-finite step on the device). Before this change a step read 13 values per micro-step plus one."""
    foreach = _reads_per_step(trainer_cache, tmp_path / "foreach", "train.fused_optimizer=off")
    assert foreach == [["__bool__"]] * 2, foreach
    fused = _reads_per_step(trainer_cache, tmp_path / "fused", "train.fused_optimizer=on")
    assert fused == [[]] * 2, fused


@pytest.mark.slow
@pytest.mark.parametrize("fused", ["off", "on"])
def test_a_non_finite_gradient_stops_the_run_before_a_checkpoint_holds_it(trainer_cache, tmp_path, fused):
    """An L_traj weight of 1e38 overflows float32: the first step's gradient norm is not finite. The run stops
    with one error naming the step, whether the optimiser checks on the host (foreach) or skips the update on
    the device and the log step reads it (fused), and writes no checkpoint."""
    path, _, test_logs = trainer_cache
    experiment = _experiment(test_logs, "loss.traj_weight=1e38", f"train.fused_optimizer={fused}",
                             "train.log_every=2", "train.checkpoint_every=1")
    with pytest.raises(TrainingError, match="step 1: non-finite gradient norm"):
        run(experiment, str(path), tmp_path / "run", progress=False)
    assert not list((tmp_path / "run" / "checkpoints").glob("*.pt"))


class LateCopier:
    """A copier whose copies end as late as the prefetcher's contract allows: a batch is copied (cloned) only
    when the prefetcher says it needs the copy finished (``copied``) or hands it over. Every call is logged, so
    the test can check the order against the loader's."""

    ahead = True

    def __init__(self, log: list[tuple[str, int]]):
        self.log = log

    def asked(self) -> None:
        return None

    def start(self, batch):
        return {"host": batch, "copy": None, "n": int(batch["sample_index"][0])}

    def copied(self, handle) -> None:
        if handle["copy"] is None:
            handle["copy"] = {k: v.clone() for k, v in handle["host"].items()}
        handle["host"] = None
        self.log.append(("copied", handle["n"]))

    def hand_over(self, handle):
        if handle["copy"] is None:
            handle["copy"] = {k: v.clone() for k, v in handle["host"].items()}
        return handle["copy"]

    def data_wait_s(self) -> float:
        return 0.0


@pytest.mark.slow
def test_prefetching_never_lets_a_slot_be_refilled_before_its_copy_has_ended(trainer_cache):
    """One DataLoader worker with shared slots (the fewest slots that work: a slot is refilled once the batch
    after the next is requested) behind the prefetcher, copies ending as late as allowed: every batch arrives
    with exactly the bytes a direct read gives, and the log shows batch n's copy ended before batch n + 2 was
    requested from the loader."""
    path, _, _ = trainer_cache
    experiment = load_experiment(REPO / "configs/demo.yaml", ["data.num_workers=1", "data.prefetch_factor=1",
                                                              "data.start_method=forkserver"])
    dataset = CacheDataset(str(path), np.arange(12), features=True)
    loader = build_loader(dataset, list(range(12)), batch_size=2, cfg=experiment.data, device=torch.device("cpu"))
    assert type(loader).__name__ == "SlotLoader" and dataset.slots is not None
    log: list[tuple[str, int]] = []

    def requested():
        for batch in loader:
            log.append(("yielded", int(batch["sample_index"][0])))
            yield batch

    direct = CacheDataset(str(path), np.arange(12), features=True)
    got = [int(b["sample_index"][0]) for b in _checked(DevicePrefetcher(requested(), LateCopier(log)), direct)]
    assert got == list(range(0, 12, 2))
    for n in range(0, 8, 2):  # batches are named by their first sample: n, n + 2, n + 4
        assert log.index(("copied", n)) < log.index(("yielded", n + 4)), log


def _checked(batches, direct: CacheDataset):
    for batch in batches:
        idx = batch["sample_index"].numpy()
        want = direct.read_batch(idx, None)
        for key in ("images", "features", "ego_status"):
            assert np.array_equal(batch[key].numpy(), want[key]), key
        yield batch


def _demo_batch(cfg, b: int = 2) -> dict[str, torch.Tensor]:
    from test_model import make_batch  # the model tests' batch of the demo config's shapes

    return make_batch(cfg, b)


@pytest.mark.slow
def test_the_forward_and_the_losses_trace_as_one_graph_and_match_eager():
    """torch.compile(fullgraph=True) of the training forward + compute_losses (aot_eager: the same graph the
    inductor backend would get, without code generation) has no graph break and gives eager's losses and
    gradients (the same ATen ops; differences only from reassociation in the traced backward)."""
    experiment = load_experiment(REPO / "configs/demo.yaml")
    torch.manual_seed(0)
    model = build_model(experiment.model).train()
    batch = _demo_batch(experiment.model)

    def step(b):
        return compute_losses(model(b), b, experiment.loss)

    eager = step(batch)
    eager["total"].backward()
    eager_grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    model.zero_grad(set_to_none=True)
    traced = torch.compile(step, backend="aot_eager", fullgraph=True)(batch)
    traced["total"].backward()
    assert set(traced) == set(eager)
    for key in eager:
        torch.testing.assert_close(traced[key], eager[key], rtol=1e-5, atol=1e-6)
    for name, grad in eager_grads.items():
        torch.testing.assert_close(dict(model.named_parameters())[name].grad, grad, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_under_bf16_autocast_the_encoder_residual_stream_stays_bf16():
    """Each block of the student encoder (online and EMA) returns bf16 under autocast, so the residual stream
    is bf16 end to end; the geometry teacher's ViT keeps its fp32 residual (its reference implementation's)."""
    from wamcore.nn.dinov2 import Block, build_dinov2

    experiment = load_experiment(REPO / "configs/demo.yaml")
    model = build_model(experiment.model).train()
    dtypes: dict[str, torch.dtype] = {}
    for name, module in model.named_modules():
        if isinstance(module, Block):
            module.register_forward_hook(lambda m, i, o, name=name: dtypes.__setitem__(name, o.dtype))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(_demo_batch(experiment.model))
    assert dtypes and all(d == torch.bfloat16 for d in dtypes.values()), dtypes
    assert any(n.startswith("target_encoder.") for n in dtypes) and any(n.startswith("encoder.") for n in dtypes)
    assert out["trajectory"].isfinite().all()
    teacher_vit = build_dinov2("vits14", depth=2)  # the teacher builds its ViTs with the fp32 residual
    seen: list[torch.dtype] = []
    teacher_vit.blocks[0].register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        teacher_vit(torch.zeros(1, 3, 28, 56))
    assert seen == [torch.float32]


@pytest.mark.slow
def test_a_compiled_run_trains_like_the_eager_one(trainer_cache, tmp_path):
    """train.compile=on (regional: every ViT block compiled in place, and the loss; backend aot_eager, which
    traces exactly what inductor would get) trains 2 steps with the eager run's losses, to float32 rounding of
    the reassociated backward."""
    path, _, test_logs = trainer_cache
    runs = {}
    for mode in ("off", "on"):
        experiment = _experiment(test_logs, f"train.compile={mode}", "train.compile_backend=aot_eager",
                                 "train.max_steps=2")
        run(experiment, str(path), tmp_path / mode, progress=False)
        lines = [json.loads(x) for x in (tmp_path / mode / "metrics.jsonl").read_text().splitlines()]
        runs[mode] = [r for r in lines if "loss" in r]
        assert [r for r in lines if r.get("event") == "start"][0]["compile"] is (mode == "on")
    for eager, compiled in zip(runs["off"], runs["on"]):
        assert compiled["loss"] == pytest.approx(eager["loss"], rel=1e-4)
