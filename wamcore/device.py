"""The torch device a command runs on: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``, checked against the installed
torch and the GPUs this process can see, so that a missing CUDA build or GPU is one line naming the fix instead
of torch's "Torch not compiled with CUDA enabled" traceback from deep inside a model build.

``auto`` is ``cuda`` when torch can use a GPU here and ``cpu`` otherwise, so on a CPU-only machine it behaves
exactly as ``cpu``.

``peak_bf16_flops`` and ``mfu``: the dense bf16 peak of a GPU by the name torch reports, and the model FLOPs
utilisation of a measured rate against it.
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


# Dense bf16 tensor-core peaks in FLOP/s, from the vendors' datasheets (dense, without sparsity), by the name
# torch.cuda.get_device_name() reports. First match wins: the specific variants come before the plain names.
PEAK_BF16_FLOPS: tuple[tuple[str, str, float], ...] = (
    ("H100 NVL", r"\bH100\b.*\bNVL\b", 835e12),
    ("H100 PCIe", r"\bH100\b.*\bPCIe\b", 756e12),
    ("H100 SXM", r"\bH100\b.*\b(HBM3|SXM\w*)\b", 989e12),  # the SXM board reports "NVIDIA H100 80GB HBM3"
    ("H200 NVL", r"\bH200\b.*\bNVL\b", 835e12),
    ("H200", r"\bH200\b", 989e12),
    ("A100", r"\bA100\b", 312e12),  # SXM4 and PCIe alike
    ("B200", r"\bB200\b", 2250e12),
    ("L40S", r"\bL40S\b", 362e12),
    ("A10", r"\bA10\b", 125e12),  # not A100, not A10G (a different chip)
)


def peak_bf16_flops(device_name: str) -> float | None:
    """Dense bf16 peak FLOP/s of the GPU torch names ``device_name`` (e.g. "NVIDIA H100 80GB HBM3"); None for a
    GPU not in ``PEAK_BF16_FLOPS``."""
    for _, pattern, peak in PEAK_BF16_FLOPS:
        if re.search(pattern, device_name, flags=re.IGNORECASE):
            return peak
    return None


def mfu(flops_per_sample: float, samples_per_s: float, peak: float) -> float:
    """Model FLOPs utilisation: achieved FLOP/s (``flops_per_sample * samples_per_s``) as a fraction of ``peak``."""
    if peak <= 0 or flops_per_sample < 0 or samples_per_s < 0:
        raise ValueError(f"mfu needs peak > 0 and non-negative rates, got flops_per_sample={flops_per_sample}, "
                         f"samples_per_s={samples_per_s}, peak={peak}")
    return flops_per_sample * samples_per_s / peak
