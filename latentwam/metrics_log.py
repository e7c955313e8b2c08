"""What a run reports: ``StepMeter`` accumulates the loss terms, valid fractions and gradient norm on the
device between logging steps (nothing is read on the host inside a step), and ``MetricsLog`` writes the
records as JSON lines (rank 0), mirrored to TensorBoard when it is installed."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import torch


class StepMeter:
    """What the log reports, accumulated on the device between logging steps: per micro-step the loss terms
    and valid fractions are stacked into one tensor and added, so that nothing is read on the host until
    ``read()`` (one transfer, on logging steps). Also counts optimiser steps whose gradient norm was not finite
    (skipped on the device by a fused optimiser) and remembers the first of them."""

    def __init__(self, device: torch.device, *, flops_per_sample: float | None):
        self.device = device
        self.flops_per_sample = flops_per_sample
        self.names: list[str] = []
        self.sums: torch.Tensor | None = None  # (len(names),) float32: sums over the optimiser steps
        self.grad_norm = torch.zeros((), dtype=torch.float32, device=device)  # its sum over the steps
        self.first_bad = torch.full((), -1, dtype=torch.int64, device=device)
        self.steps = 0  # optimiser steps since the last read
        self.since = time.perf_counter()  # the start of the interval the next log line reports
        self.excluded = 0.0  # seconds of that interval spent validating and checkpointing, not stepping

    def add_micro(self, values: dict[str, torch.Tensor], accum: int) -> None:
        names = list(values)
        if self.sums is None:
            self.names = names
            self.sums = torch.zeros(len(names), dtype=torch.float32, device=self.device)
        assert names == self.names, (names, self.names)  # the same terms every micro-step (our invariant)
        self.sums += torch.stack([v.detach().float() for v in values.values()]) / accum

    def add_step(self, grad_norm: torch.Tensor, step: int) -> None:
        """One optimiser step done (``step``: its 1-based number) with this gradient norm (a device tensor)."""
        self.grad_norm += grad_norm.detach().float()
        bad = ~torch.isfinite(grad_norm)
        self.first_bad = torch.where(bad & (self.first_bad < 0), step, self.first_bad)
        self.steps += 1

    def read(self) -> tuple[dict[str, float], int]:
        """(means over the steps since the last read, the first non-finite step or -1), in one host transfer;
        resets the sums."""
        assert self.sums is not None and self.steps > 0
        values = torch.cat([self.sums / self.steps, (self.grad_norm / self.steps)[None],
                            self.first_bad.to(torch.float32)[None]]).tolist()
        out = dict(zip([*self.names, "grad_norm"], values[:-1]))
        self.sums.zero_()
        self.grad_norm.zero_()
        self.steps = 0
        return out, int(values[-1])

    def first_nonfinite_step(self) -> int:
        """The first step with a non-finite gradient norm since the start, or -1 (one host read)."""
        return int(self.first_bad)


class MetricsLog:
    """JSON lines at ``<out>/metrics.jsonl`` (rank 0), mirrored to TensorBoard when it is installed."""

    def __init__(self, out: Path, *, enabled: bool, resume_step: int | None):
        self.path = out / "metrics.jsonl"
        self.enabled = enabled
        self._tb = None
        if not enabled:
            return
        out.mkdir(parents=True, exist_ok=True)
        if resume_step is not None and self.path.exists():
            self._truncate_after(resume_step)
        self._file = open(self.path, "a", buffering=1)
        try:
            from torch.utils.tensorboard import SummaryWriter  # needs the optional `tensorboard` package

            # purge_step drops events at steps >= it: the steps after the checkpoint, which are recomputed.
            self._tb = SummaryWriter(str(out / "tensorboard"),
                                     purge_step=None if resume_step is None else resume_step + 1)
        except ImportError:
            self._tb = None

    def _truncate_after(self, step: int) -> None:
        # Steps after the checkpoint we resume from are recomputed; drop their old lines (atomically).
        keep = []
        for line in self.path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line torn by the crash
            if rec.get("step", 0) <= step:
                keep.append(line)
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text("".join(k + "\n" for k in keep))
        os.replace(tmp, self.path)

    def write(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        self._file.write(json.dumps(record) + "\n")
        if self._tb is not None and "step" in record:
            for k, v in record.items():
                if k != "step" and isinstance(v, (int, float)) and not isinstance(v, bool):
                    self._tb.add_scalar(k, v, record["step"])

    def close(self) -> None:
        if self.enabled:
            self._file.close()
            if self._tb is not None:
                self._tb.close()
