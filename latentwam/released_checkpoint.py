"""The public Latent-WAM release's files <-> our checkpoints (``model.variant: released``).

The release publishes two files: ``model.safetensors``, 444 float32 tensors named after its own modules (no
metadata), and ``config.json``, its model config (eight sections, written with ``json.dumps(indent=2)`` and a
trailing newline). ``ReleasedLatentWAM`` (latentwam.model.released) has the release's module names everywhere
except in the backbone, which is our DINOv2 (facebookresearch names) where the release stores Hugging Face
``Dinov2Model`` names, and the EMA target encoder, which the release does not publish. So the conversion is:

* ``vision_encoder.*``: our names <-> the hub names (``wamcore.nn.dinov2_weights``): q / k / v [D, D] each
  <-> our fused ``attn.qkv`` [3D, D]; ``layer_scale{1,2}.lambda1`` <-> ``ls{1,2}.gamma``, and so on.
* ``temporal_world_model.future_decoder.layers.{0..3}.*``: one layer applied four times. Its state dict lists
  it under four names (the same tensors); the file stores four copies, which must be identical on import.
* ``target_vision_encoder.*``: not in the file; on import it is set equal to ``vision_encoder`` (what the
  release does when it loads its own file).
* Everything else: the same name, the same tensor.

Reading never runs code: only safetensors and JSON are read. The weights file's SHA-256 is computed over the
bytes that are then parsed (``--sha256`` checks it before anything else) and recorded in the checkpoint's
``source``. An imported checkpoint is an ordinary step-0 checkpoint (config, model, code version; no optimiser
state) that ``latentwam.checkpoint.load_trained_model`` and every command built on it loads.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

import torch
from torch import nn

from cache.preprocess import PIL_BICUBIC, PreprocessConfig, preprocess_record
from cache.sample import CAMERAS, FRAME_INTERVAL_S
from latentwam.checkpoint import (
    FORMAT_VERSION,
    checkpoint_path,
    list_checkpoints,
    load_trained_model,
    save_checkpoint,
)
from latentwam.config import ExperimentConfig, experiment_from_dict, to_dict
from latentwam.errors import LatentWAMError
from latentwam.model import build_model
from wamcore.config import ConfigError, apply_overrides, load_yaml
from wamcore.nn.dinov2 import DINOV2_SPECS
from wamcore.nn.dinov2_weights import StateDictMismatch, diff_state_dict, huggingface_to_ours, ours_to_huggingface
from wamcore.processes import owner_tag
from wamcore.version import code_version

logger = logging.getLogger(__name__)

RELEASE_KIND = "latent-wam release"
VISION = "vision_encoder."
TARGET = "target_vision_encoder."
RELEASED_YAML = Path(__file__).resolve().parents[1] / "configs" / "released.yaml"
WEIGHTS_NAME = "model.safetensors"
CONFIG_NAME = "config.json"
# The SHA-256 of the release's published model.safetensors, as its usage notes give it (for `--sha256`).
RELEASE_SHA256 = "b25a52e3d96b7d92faf99e6d9a61eccabb07137ca93c10d83bc1422ef0c17bb1"


# ------------------------------------------------------------------------------------------------ errors
class ReleaseError(LatentWAMError):
    """A release file (weights, config.json) or checkpoint cannot be imported or exported; names the file."""

    def __init__(self, path: str | Path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


class ReleaseDigestError(ReleaseError):
    """The weights file's SHA-256 is not the one asked for (``--sha256``)."""

    def __init__(self, path: str | Path, expected: str, actual: str):
        self.expected, self.actual = expected, actual
        super().__init__(path, f"SHA-256 {actual} is not the expected {expected}")


class ReleaseWeightsMismatch(ReleaseError):
    """The file's tensors do not fit the model: missing, unexpected or mis-shaped keys (``mismatch``), in the
    release's names."""

    def __init__(self, path: str | Path, mismatch: StateDictMismatch, *, what: str):
        self.mismatch = mismatch
        super().__init__(path, f"does not fit {what}: {mismatch.describe()}")


class ReleaseTensorError(ReleaseError):
    """One tensor of the file is unusable: another dtype than the release's float32, or a copy of the shared
    world-model layer that differs from the first copy (``reference``)."""

    def __init__(self, path: str | Path, key: str, problem: str, *, expected: Any = None, actual: Any = None):
        self.key, self.expected, self.actual = key, expected, actual
        super().__init__(path, f"{key}: {problem}")


class ReleaseConfigError(ReleaseError):
    """A config.json field our released variant cannot represent (or a malformed config.json); ``field`` is
    the dotted config.json name."""

    def __init__(self, path: str | Path, field: str, problem: str, *, expected: Any = None, actual: Any = None):
        self.field, self.expected, self.actual = field, expected, actual
        super().__init__(path, f"{field} {problem}")


# ------------------------------------------------------------------------------------------------ weights
def _check_released(model: nn.Module, source: str | Path) -> None:
    variant = getattr(getattr(model, "config", None), "variant", None)
    if variant != "released":
        raise ReleaseError(source, f"model variant {variant!r} is not 'released': only the released variant "
                           "has the public release's architecture")


def _release_layout(model: nn.Module) -> dict[str, torch.Tensor]:
    """The model's tensors under the release's names, in the model's order, without copies: q / k / v are
    views of our qkv ([3D, D] -> 3 x [D, D]), the four world-model names share one layer's tensors; the target
    encoder is left out. 444 tensors at full size (tests/test_released_weights.py lists them)."""
    own = model.state_dict()
    vision = {k[len(VISION):]: v for k, v in own.items() if k.startswith(VISION)}
    out: dict[str, torch.Tensor] = {}
    for k, v in own.items():
        if k.startswith(VISION) and VISION + "embeddings.cls_token" not in out:  # the whole encoder, here
            out.update({VISION + hf: t for hf, t in ours_to_huggingface(vision, source=VISION).items()})
        elif not k.startswith((VISION, TARGET)):
            out[k] = v
    return out


def release_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """The released model's weights in the release's layout: 444 float32 tensors at full size, each its own
    contiguous copy (the four world-model layers too), on the model's device (the meta device gives shapes)."""
    _check_released(model, type(model).__name__)
    return {k: v.detach().to(torch.float32).clone().contiguous() for k, v in _release_layout(model).items()}


def _shared_names(model: nn.Module) -> dict[str, str]:
    """name -> the first name of the same tensor, for the tensors the model registers more than once (the
    world model's one layer under four names); names in registration order."""
    first: dict[int, str] = {}
    out: dict[str, str] = {}
    for name, t in [*model.named_parameters(remove_duplicate=False), *model.named_buffers(remove_duplicate=False)]:
        ref = first.setdefault(id(t), name)
        if ref != name:
            out[name] = ref
    return out


def check_release_tensors(model: nn.Module, tensors: Mapping[str, torch.Tensor], *, source: str | Path) -> None:
    """Strict check of a file's tensors against the model: every key expected and no other, every shape,
    float32 throughout, and the copies of a shared layer identical (else the first differing key)."""
    _check_released(model, source)
    expected = _release_layout(model)
    mismatch = diff_state_dict(expected, tensors)
    if mismatch:
        raise ReleaseWeightsMismatch(source, mismatch, what="the released Latent-WAM of this config")
    for k in expected:
        if tensors[k].dtype != torch.float32:
            raise ReleaseTensorError(source, k, f"dtype {tensors[k].dtype} is not the release's torch.float32",
                                     expected=torch.float32, actual=tensors[k].dtype)
    shared = _shared_names(model)
    for k in expected:  # in the model's order: the first differing copy is named
        ref = shared.get(k)
        if ref is not None and ref in expected and not torch.equal(tensors[k], tensors[ref]):
            raise ReleaseTensorError(source, k, f"differs from {ref}: the world model's layers are one shared "
                                     "layer, the file must hold identical copies", expected=ref, actual=k)


def load_release_state_dict(model: nn.Module, tensors: Mapping[str, torch.Tensor], *, source: str | Path) -> None:
    """Load the release's tensors (``release_state_dict``'s layout) into a released-variant model, strictly
    (``check_release_tensors``); the EMA target encoder is set equal to the vision encoder."""
    check_release_tensors(model, tensors, source=source)
    hf = {k[len(VISION):]: v for k, v in tensors.items() if k.startswith(VISION)}
    vision = huggingface_to_ours(hf, source=source)  # all of q / k / v present: checked above
    ours: dict[str, torch.Tensor] = {k: v for k, v in tensors.items() if not k.startswith(VISION)}
    ours.update({VISION + k: v for k, v in vision.items()})
    for k in model.state_dict():
        if k.startswith(TARGET):
            ours[k] = vision[k[len(TARGET):]]
    model.load_state_dict(ours, strict=True)


# ------------------------------------------------------------------------------------------------ reading
_HEX64 = re.compile(r"^[0-9a-f]{64}$")


def read_release_weights(path: str | Path, *, sha256: str | None = None) -> tuple[dict[str, torch.Tensor], str]:
    """(tensors, SHA-256 hex) of a safetensors file. The digest is taken of the bytes that are then parsed and,
    given ``sha256``, compared before anything is parsed."""
    path = Path(path)
    want = None if sha256 is None else sha256.strip().lower()
    if want is not None and not _HEX64.match(want):
        raise ReleaseError(path, f"--sha256 {sha256!r} is not 64 hexadecimal digits")
    if not path.is_file():
        raise ReleaseError(path, "no such file")
    data = path.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    if want is not None and digest != want:
        raise ReleaseDigestError(path, want, digest)
    from safetensors.torch import load as load_safetensors

    try:
        tensors = load_safetensors(data)  # parses the header and copies tensors; nothing is executed
    except Exception as exc:  # safetensors raises its own error types for a damaged header
        raise ReleaseError(path, f"not a readable safetensors file ({exc})") from exc
    return dict(tensors), digest


def read_release_config(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise ReleaseError(path, f"cannot read: {exc.strerror or exc}") from exc
    except ValueError as exc:
        raise ReleaseError(path, f"not a JSON file ({exc})") from exc
    if not isinstance(data, dict):
        raise ReleaseError(path, f"expected a JSON object, got {type(data).__name__}")
    return data


# ------------------------------------------------------------------------------------------------ config.json
# The release's config.json with its default values, in its key order (what its converter writes). Fields
# our model does not use, and why (their values are carried from an imported config.json to the export):
# * geometry.model_id: the teacher's name. The model never sees the teacher, only cached features; the cache
#   records its own teacher (wam-cache build --teacher), which is what a fine-tuning run is checked against.
# * geometry.patch_start_index: where the patch tokens start in the teacher's token list (7 non-patch tokens
#   before the 512 patches); our cache stores the patch features only, already sliced.
# * data.schema_version: the version of the release's own per-sample cache files; we read our caches.
# * runtime.strict_checkpoint: whether the release's loader is strict; our import always is.
RELEASE_CONFIG: dict[str, dict[str, Any]] = {
    "vision": {"model_id": "facebook/dinov2-base", "feature_dim": 768, "crop_height": 224, "crop_width": 448},
    "geometry": {"model_id": "tencent/HunyuanWorld-Mirror", "feature_dim": 2048, "patch_start_index": 7},
    "transformer": {"model_dim": 256, "feedforward_dim": 1024, "num_layers": 4, "num_heads": 8, "dropout": 0.0},
    "trajectory": {"num_modes": 4, "time_horizon": 4.0, "interval_length": 0.5},
    "losses": {"trajectory": 1.0, "world_model": 0.2, "geometry": 0.1, "ego_status": 0.2},
    "data": {"time_offsets_s": [-1.5, 0.0, 2.0, 4.0], "num_views": 3, "scene_tokens_per_view": 16,
             "schema_version": 1},
    "runtime": {"strict_checkpoint": True},
    "training": {"learning_rate": 0.0002, "target_momentum": 0.999},
}
UNUSED_FIELDS = ("geometry.model_id", "geometry.patch_start_index", "data.schema_version",
                 "runtime.strict_checkpoint")
# The release's model is defined for these values only (its own config refuses others): its RoPE time
# positions are tables for exactly these four frames, and it has three views.
FIXED_FIELDS = {"data.time_offsets_s": [-1.5, 0.0, 2.0, 4.0], "data.num_views": 3,
                "trajectory.interval_length": FRAME_INTERVAL_S}
# The Hugging Face DINOv2 checkpoints by our backbone name (the release uses dinov2-base).
HF_BACKBONES = {"vits14": "facebook/dinov2-small", "vitb14": "facebook/dinov2-base",
                "vitl14": "facebook/dinov2-large"}


def _field(data: Mapping[str, Any], dotted: str) -> Any:
    section, name = dotted.split(".")
    return data[section][name]


def _fields(data: Mapping[str, Any]) -> list[str]:
    return [f"{s}.{n}" for s, section in data.items() for n in section]


def _set(tree: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, leaf = dotted.split(".")
    node = tree
    for part in parents:
        node = node.setdefault(part, {})
    node[leaf] = value


def _check_structure(data: Mapping[str, Any], source: str | Path) -> None:
    """Every section and field of the release's config.json present, and no other (a field we do not know
    could change the model: refused rather than ignored); the fields the release fixes at their values."""
    extra = [s for s in data if s not in RELEASE_CONFIG]
    for section, fields in RELEASE_CONFIG.items():
        if not isinstance(data.get(section), dict):
            raise ReleaseConfigError(source, section, f"is missing (expected a section with {list(fields)})")
        missing = [name for name in fields if name not in data[section]]
        if missing:
            raise ReleaseConfigError(source, f"{section}.{missing[0]}", "is missing")
        extra += [f"{section}.{name}" for name in data[section] if name not in fields]
    if extra:
        raise ReleaseConfigError(source, extra[0], "is not a field of the public release's config.json; what it "
                                 "would change in the model is unknown, so it is refused")
    for dotted, want in FIXED_FIELDS.items():
        if _field(data, dotted) != want:
            raise ReleaseConfigError(source, dotted, f"is {_field(data, dotted)!r}; the released model is defined "
                                     f"for {want!r} only", expected=want, actual=_field(data, dotted))


# Our experiment keys -> the config.json field that sets them (the import; errors name the field).
_SOURCES = {
    "model.encoder.backbone": "vision.model_id", "model.encoder.crop_hw": "vision.crop_height",
    "model.geometry.teacher_feature_dim": "geometry.feature_dim", "model.latent_dim": "transformer.model_dim",
    **{f"model.{dec}.{ours}": f"transformer.{name}" for dec in ("world_model", "trajectory") for name, ours in
       (("feedforward_dim", "ffn_dim"), ("num_layers", "num_layers"), ("num_heads", "num_heads"),
        ("dropout", "dropout"))},
    "model.trajectory.num_candidates": "trajectory.num_modes", "model.trajectory.num_poses": "trajectory.time_horizon",
    "loss.traj_weight": "losses.trajectory", "loss.wm_weight": "losses.world_model",
    "loss.align_weight": "losses.geometry", "loss.ego_weight": "losses.ego_status",
    "model.world_model.frame_offsets": "data.time_offsets_s", "model.num_cameras": "data.num_views",
    "model.encoder.num_scene_queries": "data.scene_tokens_per_view", "train.lr": "training.learning_rate",
    "model.ema.momentum_start": "training.target_momentum", "model.ema.momentum_end": "training.target_momentum",
}
_DECODER_FIELDS = {"feedforward_dim": "ffn_dim", "num_layers": "num_layers", "num_heads": "num_heads",
                   "dropout": "dropout"}  # config.json's one transformer section -> both our decoders' fields


def _experiment_values(data: Mapping[str, Any], source: str | Path) -> dict[str, Any]:
    """Experiment keys (dotted) -> values, from a structurally checked config.json (``_SOURCES``)."""
    backbone = {hf: ours for ours, hf in HF_BACKBONES.items()}.get(data["vision"]["model_id"])
    if backbone is None:
        raise ReleaseConfigError(source, "vision.model_id", f"is {data['vision']['model_id']!r}, not one of "
                                 f"{list(HF_BACKBONES.values())}")
    tr = data["trajectory"]
    steps = tr["time_horizon"] / tr["interval_length"] if isinstance(tr["time_horizon"], (int, float)) else 0.5
    if steps != int(steps) or steps < 1:
        raise ReleaseConfigError(source, "trajectory.time_horizon", f"is {tr['time_horizon']!r}, not a whole "
                                 f"number of {tr['interval_length']} s steps")
    special = {"vision.model_id": backbone, "trajectory.time_horizon": int(steps),
               "vision.crop_height": [data["vision"]["crop_height"], data["vision"]["crop_width"]],
               "data.time_offsets_s": [round(s / FRAME_INTERVAL_S) for s in data["data"]["time_offsets_s"]]}
    values = {key: special[f] if f in special else _field(data, f) for key, f in _SOURCES.items()}
    return {"model.variant": "released", "model.ema.schedule": "constant", **values}


def config_from_release_json(data: Mapping[str, Any], *, source: str | Path = CONFIG_NAME,
                             base: str | Path = RELEASED_YAML, overrides: Iterable[str] = ()) -> ExperimentConfig:
    """The experiment of a release config.json: ``base`` (configs/released.yaml) with the config.json's values,
    then ``overrides`` (``a.b=c``: what config.json cannot say, e.g. a smaller encoder's depth). Every field
    must be one our released variant represents: regenerating config.json from the experiment
    (``release_config_json``) must give back each value, else a ReleaseConfigError names the field."""
    _check_structure(data, source)
    if not Path(base).is_file():
        raise ReleaseError(base, "the released variant's base config is missing (configs/released.yaml)")
    raw = load_yaml(base)
    for key, value in _experiment_values(data, source).items():
        _set(raw, key, value)
    try:
        experiment = experiment_from_dict(apply_overrides(raw, list(overrides)))
    except ConfigError as exc:
        if exc.key in _SOURCES and not any(o.split("=")[0].strip() == exc.key for o in overrides):
            raise ReleaseConfigError(source, _SOURCES[exc.key], f"is refused by the released variant: {exc}") from exc
        raise ReleaseError(source, f"does not give a valid released-variant experiment: {exc}") from exc
    again = release_config_json(experiment, unused_from=data, source=source)
    for dotted in _fields(RELEASE_CONFIG):
        if _field(again, dotted) != _field(data, dotted):
            raise ReleaseConfigError(source, dotted, f"is {_field(data, dotted)!r}, which this experiment cannot "
                                     f"represent: it gives {_field(again, dotted)!r} (configs/released.yaml, --set)",
                                     expected=_field(again, dotted), actual=_field(data, dotted))
    return experiment


def release_config_json(experiment: ExperimentConfig, *, unused_from: Mapping[str, Any] | None = None,
                        source: str | Path = "experiment") -> dict[str, dict[str, Any]]:
    """The release's config.json (its sections, fields and key order) of a released-variant experiment. The
    fields our model does not use (``UNUSED_FIELDS``) come from ``unused_from`` (the imported config.json)
    when given, else the release's defaults. Refuses, naming the field, what the release cannot express."""
    m = experiment.model
    if getattr(m, "variant", None) != "released":
        raise ReleaseError(source, f"model.variant {getattr(m, 'variant', None)!r} is not 'released': only the "
                           "released variant has the public release's architecture")
    wm, traj, enc = m.world_model, m.trajectory, m.encoder
    for name, ours in _DECODER_FIELDS.items():
        if getattr(wm, ours) != getattr(traj, ours):
            raise ReleaseConfigError(source, f"transformer.{name}", "is one value for both decoders in the release; "
                                     f"model.world_model.{ours} is {getattr(wm, ours)!r}, model.trajectory.{ours} "
                                     f"{getattr(traj, ours)!r}")
    if m.ema.schedule != "constant" and m.ema.momentum_start != m.ema.momentum_end:
        raise ReleaseConfigError(source, "training.target_momentum", "is constant in the release; "
                                 f"model.ema is a {m.ema.schedule} schedule {m.ema.momentum_start} -> "
                                 f"{m.ema.momentum_end}")
    if enc.backbone not in HF_BACKBONES:
        raise ReleaseConfigError(source, "vision.model_id", f"cannot name backbone {enc.backbone!r}: no Hugging Face "
                                 f"DINOv2 id here (known: {sorted(HF_BACKBONES)})")
    kept = {f: _field(unused_from if unused_from is not None else RELEASE_CONFIG, f) for f in UNUSED_FIELDS}
    width = enc.embed_dim if enc.embed_dim is not None else DINOV2_SPECS[enc.backbone].embed_dim
    out = {
        "vision": {"model_id": HF_BACKBONES[enc.backbone], "feature_dim": width, "crop_height": enc.crop_hw[0],
                   "crop_width": enc.crop_hw[1]},
        "geometry": {"model_id": kept["geometry.model_id"], "feature_dim": m.geometry.teacher_feature_dim,
                     "patch_start_index": kept["geometry.patch_start_index"]},
        "transformer": {"model_dim": m.latent_dim, "feedforward_dim": wm.ffn_dim, "num_layers": wm.num_layers,
                        "num_heads": wm.num_heads, "dropout": float(wm.dropout)},
        "trajectory": {"num_modes": traj.num_candidates, "time_horizon": traj.num_poses * FRAME_INTERVAL_S,
                       "interval_length": FRAME_INTERVAL_S},
        "losses": {"trajectory": float(experiment.loss.traj_weight), "world_model": float(experiment.loss.wm_weight),
                   "geometry": float(experiment.loss.align_weight), "ego_status": float(experiment.loss.ego_weight)},
        "data": {"time_offsets_s": [o * FRAME_INTERVAL_S for o in wm.frame_offsets], "num_views": m.num_cameras,
                 "scene_tokens_per_view": enc.num_scene_queries, "schema_version": kept["data.schema_version"]},
        "runtime": {"strict_checkpoint": kept["runtime.strict_checkpoint"]},
        "training": {"learning_rate": float(experiment.train.lr), "target_momentum": float(m.ema.momentum_start)},
    }
    for dotted, want in FIXED_FIELDS.items():
        if _field(out, dotted) != want:
            raise ReleaseConfigError(source, dotted, f"would be {_field(out, dotted)!r}; the release is defined "
                                     f"for {want!r} only", expected=want, actual=_field(out, dotted))
    return out


# ------------------------------------------------------------------------------------------------ import / export
def release_inputs_record() -> dict[str, Any]:
    """The ``trained_on`` record of an imported release (what the NAVSIM agent and eval check inputs against):
    the release's camera order and NAVSIM resize + crop (1920x1080 -> 455x256 -> 448x224) with Pillow's bicubic,
    as its Hugging Face image processor resizes a raw frame (``wam-cache build --resize-filter pil_bicubic``
    cuts the same crops, bit for bit). No teacher is recorded: the release's features are not one of our
    caches' teachers, so none is compared."""
    return {"cameras": list(CAMERAS), "preprocess": preprocess_record(PreprocessConfig(interpolation=PIL_BICUBIC)),
            "teacher": None}


@dataclass(frozen=True)
class ImportedRelease:
    checkpoint: Path
    sha256: str
    num_tensors: int


def import_released(weights_path: str | Path, config_path: str | Path | None, out_dir: str | Path,
                    sha256: str | None = None, *, overrides: Iterable[str] = (),
                    trained_on: dict[str, Any] | None = None) -> ImportedRelease:
    """Write ``out_dir/checkpoints/step-00000000.pt`` from the release's files: config (configs/released.yaml
    with ``config_path``'s values, or the release's defaults without one, then ``overrides``), the model (with
    the EMA target equal to the vision encoder), code version, step 0, no optimiser state, ``trained_on``
    (default ``release_inputs_record()``) and ``source`` {kind, path, sha256, config_json, config_path}.
    ``sha256`` is checked before anything else; an ``out_dir`` that already holds a checkpoint is refused."""
    weights_path = Path(weights_path)
    tensors, digest = read_release_weights(weights_path, sha256=sha256)
    ckpt_dir = Path(out_dir) / "checkpoints"
    if list_checkpoints(ckpt_dir):
        raise ReleaseError(out_dir, f"already holds checkpoints (latest {list_checkpoints(ckpt_dir)[-1][1].name}); "
                           "import into a new --out")
    data = read_release_config(config_path) if config_path is not None else json.loads(json.dumps(RELEASE_CONFIG))
    source = config_path if config_path is not None else "the release's default config.json"
    experiment = config_from_release_json(data, source=source, overrides=overrides)
    model = build_model(experiment.model, load_weights=False)  # every weight comes from the file
    load_release_state_dict(model, tensors, source=weights_path)
    state = {
        "format_version": FORMAT_VERSION, "step": 0, "model": model.state_dict(), "config": to_dict(experiment),
        "code_version": code_version(), "cache": None,
        "trained_on": trained_on if trained_on is not None else release_inputs_record(),
        "source": {"kind": RELEASE_KIND, "path": str(weights_path.resolve()), "sha256": digest,
                   "config_json": data,
                   "config_path": None if config_path is None else str(Path(config_path).resolve())},
    }
    path = save_checkpoint(checkpoint_path(ckpt_dir, 0), state)
    return ImportedRelease(path, digest, len(tensors))


def _write_atomically(path: Path, write: Any) -> Path:
    """``write(tmp)`` to a temp file beside ``path``, fsync, rename into place, with the usual permissions
    (safetensors creates its file readable by the owner only)."""
    tmp = path.with_name(f".{path.name}.tmp{owner_tag()}")
    umask = os.umask(0)
    os.umask(umask)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~umask)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def export_released(checkpoint: str | Path, out_path: str | Path) -> tuple[Path, Path]:
    """Write a released-variant checkpoint (a file, or a run directory's latest) as the release's files:
    ``out_path`` (model.safetensors: 444 float32 tensors at full size, no metadata; a folder: its
    model.safetensors) and config.json beside it
    (``json.dumps(indent=2)`` + newline, the release's key order), each atomically. Returns both paths."""
    from safetensors.torch import save_file

    model, experiment, info = load_trained_model(checkpoint, device="cpu")
    where = info.get("path", checkpoint)
    if getattr(experiment.model, "variant", None) != "released":
        raise ReleaseError(where, f"model.variant is {getattr(experiment.model, 'variant', None)!r}: only a "
                           "'released' checkpoint has the public release's architecture; nothing written")
    recorded = (info.get("source") or {}).get("config_json")
    config = release_config_json(experiment, unused_from=recorded, source=where)
    tensors = release_state_dict(model)
    unsaid = {k: v for k, v in experiment.model.encoder.backbone_overrides().items() if k != "embed_dim"}
    if unsaid:
        logger.warning("config.json cannot record the encoder's %s: import the file with %s", sorted(unsaid),
                       " ".join(f"--set model.encoder.{k}={v}" for k, v in sorted(unsaid.items())))
    as_dir = str(out_path).endswith(("/", os.sep)) or Path(out_path).is_dir()  # a folder: model.safetensors in it
    out_path = Path(out_path) / WEIGHTS_NAME if as_dir else Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(config, indent=2) + "\n"
    weights = _write_atomically(out_path, lambda tmp: save_file(tensors, str(tmp)))
    config_path = _write_atomically(out_path.with_name(CONFIG_NAME), lambda tmp: tmp.write_text(text))
    return weights, config_path


__all__ = ["CONFIG_NAME", "RELEASE_CONFIG", "RELEASE_KIND", "RELEASE_SHA256", "ImportedRelease", "ReleaseConfigError",
           "ReleaseDigestError", "ReleaseError", "ReleaseTensorError", "ReleaseWeightsMismatch", "WEIGHTS_NAME",
           "check_release_tensors", "config_from_release_json", "export_released", "import_released",
           "load_release_state_dict", "read_release_config", "read_release_weights", "release_config_json",
           "release_inputs_record", "release_state_dict"]
