"""The torch device a command runs on: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``, checked against the installed
torch and the GPUs this process can see, so that a missing CUDA build or GPU is one line naming the fix instead
of torch's "Torch not compiled with CUDA enabled" traceback from deep inside a model build.

``auto`` is ``cuda`` when torch can use a GPU here and ``cpu`` otherwise, so on a CPU-only machine it behaves
exactly as ``cpu``.
"""

from __future__ import annotations

import os
import re
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch is imported only when a device is resolved: parsing a spec stays instant
    import torch

DEVICE_CHOICES = ("auto", "cpu", "cuda", "cuda:N")
# scripts/setup_env.sh installs a pinned torch that is a CPU build where the pip index serves one; given
# WAM_TORCH_SPEC (and WAM_TORCH_INDEX) it replaces it. PyPI's Linux `torch` wheel is a CUDA build; PyTorch's
# own index names the CUDA version.
CUDA_SETUP_HINT = ("`WAM_TORCH_SPEC=torch bash scripts/setup_env.sh` (add "
                   "WAM_TORCH_INDEX=https://download.pytorch.org/whl/cu126 to pick the CUDA version)")
_SPEC = re.compile(r"auto|cpu|cuda(?::(\d+))?")


class DeviceError(ValueError):
    """A device spec that is not one of ``DEVICE_CHOICES``, or a device this torch / machine cannot give."""

    def __init__(self, message: str, *, spec: str, expected: str, actual: str) -> None:
        super().__init__(message)
        self.spec = spec
        self.expected = expected
        self.actual = actual


class DeviceUnavailableError(DeviceError):
    """CUDA was asked for, but torch was built without it, sees no GPU, or has fewer GPUs than the index."""


def parse_device_spec(spec: str, *, option: str = "--device") -> str:
    """``spec`` itself when it is auto, cpu, cuda or cuda:N (N a non-negative integer); DeviceError otherwise.
    Needs no torch: configs check their device field with it when they are built."""
    if not isinstance(spec, str) or _SPEC.fullmatch(spec) is None:
        raise DeviceError(f"{option}={spec!r} is not a device; choose one of {', '.join(DEVICE_CHOICES)}",
                          spec=str(spec), expected=" | ".join(DEVICE_CHOICES), actual=str(spec))
    return spec


def resolve_device(spec: str, *, option: str = "--device") -> torch.device:
    """The torch device for ``spec`` (see ``parse_device_spec``): ``cpu``, ``cuda`` (torch's current GPU) or
    ``cuda:N``; ``auto`` gives ``cuda`` when torch can use a GPU, else ``cpu``. Nothing is allocated on a GPU
    here (a torchrun rank picks its own GPU afterwards). ``option`` names the setting in messages
    (``--device``, ``train.device``). Raises DeviceUnavailableError, one line naming the fix, when CUDA is
    asked for and cannot be used."""
    import torch

    m = _SPEC.fullmatch(parse_device_spec(spec, option=option))
    assert m is not None  # parse_device_spec raised for anything _SPEC does not match
    if spec == "cpu" or (spec == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    index = int(m.group(1)) if m.group(1) is not None else None
    _check_cuda(spec, index, option)
    return torch.device("cuda") if index is None else torch.device("cuda", index)


def _check_cuda(spec: str, index: int | None, option: str) -> None:
    import torch

    if not torch.backends.cuda.is_built():
        raise DeviceUnavailableError(
            f"{option}={spec}: the installed torch {torch.__version__} has no CUDA; install a CUDA build with "
            f"{CUDA_SETUP_HINT}, or use {option}=cpu", spec=spec, expected="a torch built with CUDA",
            actual=f"torch {torch.__version__} without CUDA")
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if count == 0:
        visible = os.environ.get("CUDA_VISIBLE_DEVICES")
        where = f" (CUDA_VISIBLE_DEVICES={visible!r})" if visible is not None else ""
        raise DeviceUnavailableError(
            f"{option}={spec}: torch {torch.__version__} has CUDA but sees no GPU{where}; "
            f"check the NVIDIA driver (nvidia-smi), or use {option}=cpu", spec=spec, expected="at least one GPU",
            actual="0 GPUs visible")
    if index is not None and index >= count:
        raise DeviceUnavailableError(
            f"{option}={spec}: only {count} GPU{'s' if count > 1 else ''} visible (cuda:0 to cuda:{count - 1}); "
            f"pick one of those, or use {option}=cpu", spec=spec, expected=f"cuda:0 to cuda:{count - 1}",
            actual=spec)
