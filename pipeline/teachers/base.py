"""The teacher interface and registry.

A teacher is a frozen network that turns the M preprocessed views of one frame into per-patch features.
Inputs (batched over B frames), all as torch tensors on the teacher's device:

* ``images``      uint8   (B, M, H, W, 3)  RGB crops, exactly the pixels stored in the cache
* ``intrinsics``  float32 (B, M, 3, 3)     K' in pixels of the crop
* ``cam2world``   float32 (B, M, 4, 4)     camera-to-world, OpenCV axes, relative to view 0

Output: ``(B, M, S, D)`` features with S = (H / patch) * (W / patch) patches in row-major order and
D = ``feature_dim``; returned as float32 on the teacher's device (the builder casts
to the cache dtype). Teachers run in eval mode under ``torch.no_grad``; the caller handles autocast.
A teacher whose ``supports_out`` is True also takes ``out=``, a (B, M, S, D) tensor on any device and of
any dtype that receives the features cast to its dtype (the builder passes the cache's shard buffer,
saving a float32 host copy and a cast pass); it then returns ``out``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol

import torch


class TeacherError(ValueError):
    """A teacher cannot be built or its weights cannot be loaded; names the teacher/file and the problem."""


@dataclass(frozen=True)
class TeacherInfo:
    """Provenance recorded in every cache (group attribute ``teacher``)."""

    name: str
    source: str  # e.g. "tencent/HunyuanWorld-Mirror" or "built-in random (seed 0)"
    feature_dim: int
    patch_size: int
    patch_start_idx: int
    layer: str
    license_name: str
    license_notice: str
    weights_path: str | None = None
    weights_sha256: str | None = None
    config: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "source": self.source,
            "feature_dim": self.feature_dim,
            "patch_size": self.patch_size,
            "patch_start_idx": self.patch_start_idx,
            "layer": self.layer,
            "license_name": self.license_name,
            "license_notice": self.license_notice,
            "weights_path": self.weights_path,
            "weights_sha256": self.weights_sha256,
            "config": self.config,
        }


class Teacher(Protocol):
    info: TeacherInfo

    def __call__(
        self, images: torch.Tensor, intrinsics: torch.Tensor, cam2world: torch.Tensor
    ) -> torch.Tensor:  # (B, M, S, D)
        ...


TeacherFactory = Callable[..., Any]
_REGISTRY: dict[str, TeacherFactory] = {}


def register_teacher(name: str) -> Callable[[TeacherFactory], TeacherFactory]:
    """Decorator: ``@register_teacher("tiny") def build(weights=None, device="cpu", **options)``."""

    def deco(factory: TeacherFactory) -> TeacherFactory:
        if name in _REGISTRY:
            raise ValueError(f"teacher {name!r} registered twice")
        _REGISTRY[name] = factory
        return factory

    return deco


def available_teachers() -> list[str]:
    _import_builtin()
    return sorted(_REGISTRY)


def build_teacher(name: str, *, weights: str | Path | None = None, device: str = "cpu", **options: Any):
    """Build a registered teacher in eval mode on ``device``."""
    _import_builtin()
    if name not in _REGISTRY:
        raise TeacherError(f"unknown teacher {name!r}; available: {sorted(_REGISTRY)}")
    return _REGISTRY[name](weights=weights, device=device, **options)


def _import_builtin() -> None:
    # Importing the modules registers them; done lazily so `import pipeline` stays cheap.
    import importlib

    for mod in ("tiny", "worldmirror", "vggt"):
        try:
            importlib.import_module(f"pipeline.teachers.{mod}")
        except ModuleNotFoundError as exc:
            if exc.name != f"pipeline.teachers.{mod}":
                raise


def sha256_file(path: str | Path, chunk_bytes: int = 1 << 24) -> str:
    """sha256 of a (possibly multi-GB) weights file, streamed."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk_bytes)
            if not block:
                break
            h.update(block)
    return h.hexdigest()
