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

import collections.abc
import hashlib
import inspect
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol

import torch

from pipeline.errors import PipelineError
from pipeline.teachers import NO_TEACHER


class TeacherError(PipelineError):
    """A teacher cannot be built or its weights cannot be loaded; names the teacher/file and the problem (a
    PipelineError, so a ValueError)."""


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
    """Build a registered teacher in eval mode on ``device``; ``options`` are checked against its constructor
    first (``parse_teacher_options``)."""
    options = parse_teacher_options(name, options)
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


@dataclass(frozen=True)
class Range:
    """Bounds of a numeric teacher option, stated in its annotation: ``Annotated[int, Range(min=1)]``."""

    min: float | None = None
    max: float | None = None

    def describe(self) -> str:
        if self.min is not None and self.max is not None:
            return f" in [{self.min}, {self.max}]"
        return f" >= {self.min}" if self.min is not None else (f" <= {self.max}" if self.max is not None else "")

    def holds(self, value: float) -> bool:
        return (self.min is None or value >= self.min) and (self.max is None or value <= self.max)


# Options with a command-line flag of their own, never a --teacher-option.
_OWN_FLAGS = {"weights": "--teacher-weights", "device": "--device"}
_INT_RE = re.compile(r"^[+-]?[0-9]+$")


class _BadValue(Exception):
    """A value does not fit an annotation; ``expected`` says what would."""

    def __init__(self, expected: str):
        super().__init__(expected)
        self.expected = expected


def teacher_options(name: str) -> dict[str, Any]:
    """The options teacher ``name`` takes (its factory's keyword parameters): option -> annotation."""
    _import_builtin()
    if name not in _REGISTRY:
        raise TeacherError(f"unknown teacher {name!r}; available: {sorted(_REGISTRY)} (or {NO_TEACHER!r}: "
                           "a cache without features)")
    factory = _REGISTRY[name]
    hints = typing.get_type_hints(factory, include_extras=True)
    return {p.name: hints.get(p.name, Any) for p in inspect.signature(factory).parameters.values()
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name not in _OWN_FLAGS}


def parse_teacher_options(name: str, options: Mapping[str, Any]) -> dict[str, Any]:
    """``options`` checked against teacher ``name``'s constructor: every key must be one of its options, every
    value of the option's annotated type (and within its ``Range``). Strings, as ``--teacher-option KEY=VALUE``
    gives them, are parsed per the annotation ("64" for an int, "true" for a bool, "1,0,1" or "[1,0,1]" for a
    sequence, "none" for an optional); a value of another type is refused, never truncated or guessed.
    Raises TeacherError naming the option, what it expects and the value given."""
    known = teacher_options(name)
    out: dict[str, Any] = {}
    for key, value in options.items():
        if key in _OWN_FLAGS:
            raise TeacherError(f"teacher {name!r}: {key} is not a teacher option; use {_OWN_FLAGS[key]}")
        if key not in known:
            raise TeacherError(f"teacher {name!r} has no option {key!r}; its options: {', '.join(sorted(known))}")
        try:
            out[key] = _parse_value(value, known[key])
        except _BadValue as exc:
            raise TeacherError(f"teacher {name!r} option {key}: expected {exc.expected}, got {value!r}") from None
    return out


def _parse_value(value: Any, tp: Any) -> Any:
    """``value`` as annotation ``tp`` says (module doc of ``parse_teacher_options``); _BadValue if it cannot."""
    bounds = Range()
    if typing.get_origin(tp) is typing.Annotated:
        tp, *extras = typing.get_args(tp)
        bounds = next((e for e in extras if isinstance(e, Range)), bounds)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        return _parse_union(value, args)
    if origin is typing.Literal:
        for choice in args:
            if value == choice or (isinstance(value, str) and value == str(choice)):
                return choice
        raise _BadValue(f"one of {list(args)}")
    if origin in (tuple, list, collections.abc.Sequence):
        return _parse_sequence(value, args[0] if args else Any)
    if tp is bool:
        return _parse_bool(value)
    if tp in (int, float):
        return _parse_number(value, tp, bounds)
    if tp is str and isinstance(value, str):
        return value
    raise _BadValue(getattr(tp, "__name__", str(tp)))


def _parse_union(value: Any, args: tuple[Any, ...]) -> Any:
    if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
        if type(None) in args:
            return None
    wanted = []
    for arg in args:
        if arg is type(None):
            continue
        try:
            return _parse_value(value, arg)
        except _BadValue as exc:
            wanted.append(exc.expected)
    raise _BadValue(" or ".join(wanted) + (" or none" if type(None) in args else ""))


def _parse_sequence(value: Any, inner: Any) -> list[Any]:
    if isinstance(value, str):
        text = value.strip().removeprefix("[").removesuffix("]")
        value = [v.strip() for v in text.split(",")] if text.strip() else []
    if not isinstance(value, (list, tuple)):
        raise _BadValue("a list such as 1,0,1")
    try:
        return [_parse_value(v, inner) for v in value]
    except _BadValue as exc:
        raise _BadValue(f"a list (e.g. 1,0,1) of values each {exc.expected}") from None


def _parse_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.lower() in ("true", "false"):
        return value.lower() == "true"
    raise _BadValue("true or false")


def _parse_number(value: Any, tp: type, bounds: Range) -> int | float:
    what = ("an integer" if tp is int else "a number") + bounds.describe()
    if isinstance(value, str):
        text = value.strip()
        try:
            if tp is int and not _INT_RE.match(text):
                raise ValueError(text)
            value = tp(text)
        except ValueError:
            raise _BadValue(what) from None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (tp is int and not isinstance(value, int)):
        raise _BadValue(what)  # 1e1 for an integer is refused, not truncated
    if tp is float and value != value:
        raise _BadValue(what)  # NaN
    if not bounds.holds(value):
        raise _BadValue(what)
    return tp(value)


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
