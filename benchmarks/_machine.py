"""One description of the machine a benchmark ran on, for docs/benchmarks.md."""

from __future__ import annotations

import importlib.metadata
import os
import platform
from pathlib import Path


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def describe_machine(packages: tuple[str, ...] = ()) -> str:
    """CPUs and model, RAM, GPU, load at the start, Python, torch (+ threads) and the named packages' versions."""
    import torch

    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    gpu = f"GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else "no GPU"
    versions = "".join(f", {p} {importlib.metadata.version(p)}" for p in packages)
    return (f"{os.cpu_count()} CPUs ({cpu_model()}), {mem:.0f} GiB RAM, {gpu}, load average {os.getloadavg()[0]:.1f} "
            f"at the start; Python {platform.python_version()}, torch {torch.__version__} "
            f"({torch.get_num_threads()} threads){versions}")
