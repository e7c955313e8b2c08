"""The next micro-batch on the device before it is needed (``DevicePrefetcher``), and what the compute stream
waited for data (``data_wait_s``).

On CUDA the host-to-device copy of batch k+1 runs on a side stream while the compute stream works on batch k;
the compute stream waits only on batch k+1's copy event. The copies read the loader's host batches in place:
shared-memory slots registered with the CUDA driver once (``latentwam.shared_slots``), or the DataLoader's
pinned batches, so that nothing is copied on the host per batch.

The slot rule: a host batch stays referenced, and is not requested past, until its copy has completed. The
loader may refill batch n's memory once batch n + 2 has been requested (``SlotLoader``'s contract), so before
asking for batch n + 2 the prefetcher waits on the host for batch n's copy event (issued two batches earlier, so
in practice already complete: the wait is for the copy engine only, never for compute) and drops its views.

On the CPU there is nothing to copy: batches pass through unchanged, and the data wait is the host time spent
getting the next batch. ``Copier`` is the seam between the ordering rules and the device: ``CudaCopier`` for
CUDA, ``PassThrough`` for the CPU (the tests drive the rules with a copier whose copies finish late).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Iterator, Protocol

import torch


HOST_KEYS = frozenset({"sample_index"})
"""Keys that stay on the host: the model never reads them, and the trainer's trace and position do."""


class Copier(Protocol):
    """Starts a batch's host-to-device copy and says when the device has it. ``ahead``: whether the prefetcher
    should fetch and start the next batch before handing out the current one (False: nothing to overlap)."""

    ahead: bool

    def asked(self) -> None:
        """The next batch is being asked for (the compute stream has the previous one's work queued)."""

    def start(self, batch: dict[str, torch.Tensor]) -> Any:
        """Begin copying ``batch``; returns a handle for the methods below."""

    def copied(self, handle: Any) -> None:
        """Block the host until the copy has finished reading the host batch, and drop the host batch (its
        memory may be reused from now on)."""

    def hand_over(self, handle: Any) -> dict[str, torch.Tensor]:
        """The device batch, usable by the compute stream from now on (the compute stream waits for the copy,
        the host does not)."""

    def data_wait_s(self) -> float:
        """Seconds the compute stream waited for data since the last call (reads on the host: call on logging
        steps only)."""


class PassThrough:
    """CPU: the batch is already where the model runs, and the host computes synchronously, so there is
    nothing to overlap: batches are fetched when asked for, and the data wait is the host time spent getting
    them."""

    ahead = False

    def __init__(self) -> None:
        self._wait = 0.0
        self._t0 = 0.0

    def asked(self) -> None:
        self._t0 = time.perf_counter()

    def start(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return batch

    def copied(self, handle: dict[str, torch.Tensor]) -> None:
        return None

    def hand_over(self, handle: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        self._wait += time.perf_counter() - self._t0
        return handle

    def data_wait_s(self) -> float:
        wait, self._wait = self._wait, 0.0
        return wait


@dataclass
class _CudaCopy:
    host: dict[str, torch.Tensor] | None  # kept referenced until the copy has read it
    device: dict[str, torch.Tensor]
    done: torch.cuda.Event


@dataclass
class CudaCopier:
    """Copies on a side stream. The data wait is measured on the compute stream with CUDA events: from the
    point where the compute stream has run the previous micro-batch's queued work (an event recorded when the
    next batch is asked for) to the point where this batch's copy has arrived and the host has queued it (an
    event recorded when it is handed over). When the host is ahead and the copy is done, both complete at once."""

    device: torch.device
    ahead = True
    stream: torch.cuda.Stream = field(init=False)
    _marks: list[tuple[torch.cuda.Event, torch.cuda.Event]] = field(default_factory=list)
    _asked: torch.cuda.Event | None = None

    def __post_init__(self) -> None:
        self.stream = torch.cuda.Stream(device=self.device)

    def asked(self) -> None:
        self._asked = torch.cuda.Event(enable_timing=True)
        self._asked.record(torch.cuda.current_stream(self.device))

    def start(self, batch: dict[str, torch.Tensor]) -> _CudaCopy:
        with torch.cuda.stream(self.stream):
            device = {k: v if k in HOST_KEYS else v.to(self.device, non_blocking=True) for k, v in batch.items()}
            done = torch.cuda.Event()
            done.record(self.stream)
        return _CudaCopy(batch, device, done)

    def copied(self, handle: _CudaCopy) -> None:
        handle.done.synchronize()  # the copy engine only; compute is not waited for
        handle.host = None

    def hand_over(self, handle: _CudaCopy) -> dict[str, torch.Tensor]:
        compute = torch.cuda.current_stream(self.device)
        compute.wait_event(handle.done)
        for k, t in handle.device.items():
            if k in HOST_KEYS:
                continue
            # Allocated on the side stream, used on the compute stream: the caching allocator must not give
            # this memory to the next copy until the compute stream is done with it.
            t.record_stream(compute)
        ready = torch.cuda.Event(enable_timing=True)
        ready.record(compute)
        if self._asked is not None:
            self._marks.append((self._asked, ready))
            self._asked = None
        return handle.device

    def data_wait_s(self) -> float:
        marks, self._marks = self._marks, []
        if marks:
            marks[-1][1].synchronize()
        return sum(a.elapsed_time(b) for a, b in marks) / 1000.0


class DevicePrefetcher:
    """Iterates ``batches`` (host batches of a loader) as device batches, one copy ahead where the copier
    overlaps copies (see the module docstring for the slot rule). The copier keeps the data-wait clock, so one
    copier can serve the prefetchers of successive epochs."""

    def __init__(self, batches: Iterator[dict[str, torch.Tensor]], copier: Copier):
        self._batches = batches
        self._copier = copier
        self._pending: Any = None  # the next batch, its copy in flight
        self._previous: Any = None  # the batch handed out last: its copy must end before the one after next
        self._exhausted = False

    def __iter__(self) -> "DevicePrefetcher":
        return self

    def _fetch(self) -> Any:
        batch = next(self._batches, None)
        if batch is None:
            self._exhausted = True
            return None
        return self._copier.start(batch)

    def __next__(self) -> dict[str, torch.Tensor]:
        self._copier.asked()
        if self._pending is None and not self._exhausted:
            self._pending = self._fetch()
        current, self._pending = self._pending, None
        if current is None:
            raise StopIteration
        if self._copier.ahead:
            if self._previous is not None:  # the loader may reuse its memory once the batch after next is asked for
                self._copier.copied(self._previous)
            self._previous = current
            self._pending = self._fetch()
        return self._copier.hand_over(current)


def copier_for(device: torch.device) -> Copier:
    """The copier of ``device``: a side-stream copier on CUDA, a pass-through elsewhere."""
    return CudaCopier(device) if device.type == "cuda" else PassThrough()


__all__ = ["HOST_KEYS", "Copier", "CudaCopier", "DevicePrefetcher", "PassThrough", "copier_for"]
