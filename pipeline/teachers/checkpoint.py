"""Reading a teacher's official checkpoint by its own tensor names (no conversion step for the user).

A checkpoint folder holds ``model.safetensors`` (or a raw ``model.pt`` state dict) and usually the
``config.json`` written by huggingface_hub's ``PyTorchModelHubMixin``. Only the tensors under the
geometry transformer's prefix are read (tensor by tensor, so the heads' gigabytes are never loaded);
head tensors are skipped knowingly; anything else, any tensor the model lacks, and any shape mismatch
is an error that lists the names.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

import torch
from torch import nn

from wamcore.nn.dinov2_weights import diff_state_dict
from wamcore.pickle_scan import weights_only_refusal

from .base import TeacherError, TeacherInfo, sha256_file

WEIGHT_FILES = ("model.safetensors", "model.pt", "model.pth")


@dataclass(frozen=True)
class CheckpointFiles:
    weights: Path
    config: Path | None  # config.json beside the weights, when present


def locate_checkpoint(teacher: str, weights: str | Path | None) -> CheckpointFiles:
    """A folder (with model.safetensors / model.pt) or a weights file; config.json is looked up beside it."""
    if weights is None:
        raise TeacherError(
            f"teacher {teacher!r} needs its checkpoint: pass --teacher-weights PATH (the folder with "
            "model.safetensors and config.json, or the .safetensors file itself)"
        )
    p = Path(weights).expanduser()
    if p.is_dir():
        found = [p / name for name in WEIGHT_FILES if (p / name).is_file()]
        if not found:
            raise TeacherError(f"teacher {teacher!r}: {p} holds none of {list(WEIGHT_FILES)}")
        p = found[0]
    elif not p.is_file():
        raise TeacherError(f"teacher {teacher!r}: weights {p} do not exist")
    cfg = p.parent / "config.json"
    return CheckpointFiles(p, cfg if cfg.is_file() else None)


def read_config_json(teacher: str, path: Path | None) -> dict:
    if path is None:
        return {}
    try:
        cfg = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise TeacherError(f"teacher {teacher!r}: cannot read {path}: {exc}") from exc
    if not isinstance(cfg, dict):
        raise TeacherError(f"teacher {teacher!r}: {path} is not a JSON object")
    return cfg


class _TensorSource:
    """Uniform lazy access to the tensors of a .safetensors file or a torch state-dict file."""

    def __init__(self, teacher: str, path: Path):
        self.path = path
        self._st = None
        self._sd: dict[str, torch.Tensor] = {}  # the state dict of a torch file (a safetensors file: _st)
        try:
            if path.suffix == ".safetensors":
                from safetensors import safe_open

                self._st = safe_open(str(path), framework="pt", device="cpu")
            else:
                obj = torch.load(str(path), map_location="cpu", weights_only=True, mmap=True)
                if isinstance(obj, dict) and isinstance(obj.get("model"), dict):
                    obj = obj["model"]
                if not isinstance(obj, dict):
                    raise TypeError(f"expected a state dict, got {type(obj).__name__}")
                self._sd = obj
        except Exception as exc:  # corrupt header, truncated file, pickle with non-tensor objects
            refused = weights_only_refusal(path, exc)  # a crafted file: one line, no advice to load it unsafely
            if refused is not None:
                raise TeacherError(f"teacher {teacher!r}: refused weights {path}: {refused}") from None
            raise TeacherError(f"teacher {teacher!r}: cannot read weights {path}: {exc}") from exc

    def keys(self) -> list[str]:
        return list(self._st.keys()) if self._st is not None else list(self._sd.keys())

    def shape(self, key: str) -> tuple[int, ...]:
        if self._st is not None:
            return tuple(self._st.get_slice(key).get_shape())
        return tuple(self._sd[key].shape)

    def get(self, key: str) -> torch.Tensor:
        return self._st.get_tensor(key) if self._st is not None else self._sd[key]


@dataclass(frozen=True)
class LoadReport:
    loaded: int
    skipped_heads: int
    skipped_prefixes: tuple[str, ...]


def load_prefixed_weights(
    teacher: str,
    model: nn.Module,
    path: Path,
    *,
    prefix: str,
    skip_prefixes: Iterable[str],
    rename: Mapping[str, str] | None = None,
    skip_names: Iterable[str] = (),
) -> LoadReport:
    """Load the tensors ``prefix + name`` of ``path`` into ``model`` strictly, by name and shape.

    ``model`` may live on the meta device: it is checked there and allocated on the CPU only when the
    file fits (a strict load sets every parameter and persistent buffer).

    ``skip_prefixes`` (e.g. the prediction heads) and ``skip_names`` (constants stored as buffers) are
    ignored knowingly; every other tensor outside ``prefix`` is reported as unexpected. ``rename`` maps
    a file name (after the prefix) to the model's name where they differ; errors use the file's names.
    """
    rename = dict(rename or {})
    back = {v: k for k, v in rename.items()}
    src = _TensorSource(teacher, path)
    skip_prefixes = tuple(skip_prefixes)
    skip_names = set(skip_names)
    wanted: dict[str, str] = {}  # model name -> file name
    unexpected_outside: list[str] = []
    skipped = 0
    for key in src.keys():
        if key.startswith(prefix):
            name = rename.get(key[len(prefix):], key[len(prefix):])
            if name in skip_names:
                skipped += 1
                continue
            wanted[name] = key
        elif key.startswith(skip_prefixes):
            skipped += 1
        else:
            unexpected_outside.append(key)
    expected = model.state_dict()
    got_shapes = {name: torch.empty(src.shape(key), device="meta") for name, key in wanted.items()}
    mismatch = diff_state_dict(expected, got_shapes)
    def file_name(n: str) -> str:
        return prefix + back.get(n, n)

    mismatch.unexpected = sorted([file_name(n) for n in mismatch.unexpected] + unexpected_outside)
    mismatch.missing = [file_name(n) for n in mismatch.missing]
    mismatch.shape_mismatch = [(file_name(n), e, g) for n, e, g in mismatch.shape_mismatch]
    if mismatch:
        raise TeacherError(f"teacher {teacher!r}: weights {path} do not fit the model: {mismatch.describe()}")
    if any(t.is_meta for t in expected.values()):
        # Built on the meta device (no 10-second random init of a 1B model): allocate, then fill every tensor.
        model.to_empty(device="cpu")
        reset_constants = getattr(model, "reset_constants", None)
        if callable(reset_constants):
            reset_constants()  # non-persistent buffers (not in the file)
        expected = model.state_dict()
    with torch.no_grad():
        for name, key in wanted.items():
            expected[name].copy_(src.get(key))  # state_dict tensors share storage with the parameters
    return LoadReport(loaded=len(wanted), skipped_heads=skipped, skipped_prefixes=skip_prefixes)


def checkpoint_teacher_info(
    *,
    name: str,
    source: str,
    license_name: str,
    license_notice: str,
    cfg,  # GeometryTransformerConfig
    files: CheckpointFiles,
    raw_config: dict,
    report: LoadReport,
    compute_sha256: bool,
    conventions: Mapping[str, object],
) -> TeacherInfo:
    """TeacherInfo of a geometry transformer loaded from a checkpoint (WorldMirror and VGGT alike): the last
    block's concat(frame, global) patch tokens, the file's sha256 and what the loader read or skipped."""
    return TeacherInfo(
        name=name,
        source=source,
        feature_dim=2 * cfg.embed_dim,
        patch_size=cfg.patch_size,
        patch_start_idx=cfg.patch_start_idx,
        layer=f"block {cfg.depth - 1} (last): concat(frame_out, global_out), patch tokens only",
        license_name=license_name,
        license_notice=license_notice,
        weights_path=str(files.weights.resolve()),
        weights_sha256=sha256_file(files.weights) if compute_sha256 else None,
        config={
            "geometry_transformer": cfg.to_dict(),
            "config_json": raw_config,
            **conventions,
            "tensors_loaded": report.loaded,
            "head_tensors_skipped": report.skipped_heads,
        },
    )
