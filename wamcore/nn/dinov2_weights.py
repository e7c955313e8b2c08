"""Loading official DINOv2 weights from a local file into ``wamcore.nn.dinov2.DinoVisionTransformer``.

Two formats, detected from the tensor names (not the file extension):

* **facebookresearch** (``dinov2_vitb14_pretrain.pth``, ``..._reg4_pretrain.pth``): our own parameter
  names. Training checkpoints nest blocks as ``blocks.{chunk}.{i}`` (chunked blocks keep their global
  index ``i``) and may wrap the state dict in ``model`` / ``state_dict`` / ``teacher`` with a
  ``backbone.`` or ``module.`` prefix; all of that is unwrapped.
* **Hugging Face transformers** (``facebook/dinov2-*`` ``model.safetensors`` or ``pytorch_model.bin``,
  also ``facebook/dinov2-with-registers-*``): ``embeddings.*``, ``encoder.layer.{i}.*``, ``layernorm.*``;
  q / k / v are stored separately and fused into our ``qkv``; ``layer_scale{1,2}.lambda1`` ->
  ``ls{1,2}.gamma``. Both the hub names (``attention.attention.query``, ``attention.output.dense``) and
  transformers 5's runtime names (``attention.q_proj`` ... ``o_proj``) are accepted.
  ``huggingface_to_ours`` / ``ours_to_huggingface`` are the name conversion alone, both ways (the
  latter writes the hub names), for files that hold a DINOv2 inside a larger model.

Position-embedding interpolation differs between the sources for the same weights: the facebookresearch
hub models use ``scale_factor = (h + 0.1) / 37`` without antialias (plain) or size-based bicubic with
antialias (reg4), transformers' ``Dinov2Model`` uses size-based bicubic without antialias and
``Dinov2WithRegistersModel`` size-based with antialias. ``load_dinov2_weights(..., interpolation="source")``
(the default) sets the model's spec to the convention of the file's source, so a model loaded from a
transformers file reproduces transformers' outputs and one loaded from a hub ``.pth`` reproduces the hub
model; ``interpolation="keep"`` leaves the spec as built.

Missing keys, unexpected keys and shape mismatches are listed by name in a ``DinoV2WeightsError``.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Mapping, TypedDict

import torch

from wamcore.pickle_scan import weights_only_refusal

from .dinov2 import DINOV2_SPECS, DinoV2Spec, DinoVisionTransformer

FB_FORMAT = "facebookresearch"
HF_FORMAT = "huggingface"


@dataclass
class StateDictMismatch:
    """Differences between the tensors a model expects and those a file provides."""

    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    # name, expected, got
    shape_mismatch: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.missing or self.unexpected or self.shape_mismatch)

    def describe(self, limit: int = 12) -> str:
        def names(items: list[str]) -> str:
            more = f" ... (+{len(items) - limit} more)" if len(items) > limit else ""
            return ", ".join(items[:limit]) + more

        parts = []
        if self.missing:
            parts.append(f"{len(self.missing)} missing: {names(self.missing)}")
        if self.unexpected:
            parts.append(f"{len(self.unexpected)} unexpected: {names(self.unexpected)}")
        if self.shape_mismatch:
            shown = [f"{n} expected {list(e)} got {list(g)}" for n, e, g in self.shape_mismatch]
            parts.append(f"{len(shown)} with a different shape: {names(shown)}")
        return "; ".join(parts)


def diff_state_dict(expected: Mapping[str, torch.Tensor], got: Mapping[str, torch.Tensor]) -> StateDictMismatch:
    """Compare by name and shape (``expected`` usually ``model.state_dict()``)."""
    out = StateDictMismatch(
        missing=sorted(k for k in expected if k not in got),
        unexpected=sorted(k for k in got if k not in expected),
    )
    for k in sorted(set(expected) & set(got)):
        if tuple(expected[k].shape) != tuple(got[k].shape):
            out.shape_mismatch.append((k, tuple(expected[k].shape), tuple(got[k].shape)))
    return out


class DinoV2WeightsError(ValueError):
    """A DINOv2 weights file cannot be read or does not fit the model; names the file and the tensors."""

    def __init__(self, path: str | Path, problem: str, mismatch: StateDictMismatch | None = None):
        self.path = str(path)
        self.problem = problem
        self.mismatch = mismatch
        super().__init__(f"{path}: {problem}")


@dataclass(frozen=True)
class DinoV2Checkpoint:
    """A checkpoint converted to our names; ``source_format`` is FB_FORMAT or HF_FORMAT."""

    path: str
    source_format: str
    state_dict: dict[str, torch.Tensor]

    @property
    def num_register_tokens(self) -> int:
        reg = self.state_dict.get("register_tokens")
        return 0 if reg is None else int(reg.shape[1])

    def source_interpolation(self) -> SourceInterpolation:
        """The pos-embed interpolation of the model family this file comes from (module docstring)."""
        if self.source_format == HF_FORMAT:
            return {"interpolate_offset": 0.0, "interpolate_antialias": self.num_register_tokens > 0}
        if self.num_register_tokens:
            return {"interpolate_offset": 0.0, "interpolate_antialias": True}
        return {"interpolate_offset": 0.1, "interpolate_antialias": False}


class SourceInterpolation(TypedDict):
    """The ``DinoV2Spec`` fields that say how a model family interpolates its pos-embed grid."""

    interpolate_offset: float
    interpolate_antialias: bool


# ------------------------------------------------------------------------------------------------ reading
def _read_raw(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise DinoV2WeightsError(path, "no such file")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            return dict(load_file(str(path)))
        except Exception as exc:  # safetensors raises its own error types for corrupt headers
            raise DinoV2WeightsError(path, f"not a readable safetensors file ({exc})") from exc
    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:
        refused = weights_only_refusal(path, exc)  # a crafted file: one line, no advice to load it unsafely
        if refused is not None:
            raise DinoV2WeightsError(path, f"refused: {refused}") from None
        raise DinoV2WeightsError(path, f"not a readable torch checkpoint ({exc})") from exc
    # Training checkpoints wrap the weights (dinov2's own: {"teacher": {"backbone.<name>": ...}, ...});
    # the hub .pth files are the plain state dict.
    while isinstance(obj, dict):
        inner = next((obj[k] for k in ("model", "state_dict", "teacher") if isinstance(obj.get(k), dict)), None)
        if inner is None:
            break
        obj = inner
    if not isinstance(obj, dict):
        raise DinoV2WeightsError(path, f"expected a state dict, got {type(obj).__name__}")
    return {k: v for k, v in obj.items() if isinstance(v, torch.Tensor)}


def _strip_prefix(sd: dict[str, torch.Tensor], anchor: str) -> dict[str, torch.Tensor]:
    """Remove a common prefix (``module.``, ``backbone.``, ``dinov2.`` ...) in front of ``anchor``."""
    for k in sd:
        if k.endswith(anchor):
            prefix = k[: -len(anchor)]
            if prefix:
                return {key[len(prefix):]: v for key, v in sd.items() if key.startswith(prefix)}
            return sd
    return sd


_CHUNKED = re.compile(r"^blocks\.(\d+)\.(\d+)\.(.*)$")


def _from_facebookresearch(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    sd = _strip_prefix(sd, "patch_embed.proj.weight")
    out = {}
    for k, v in sd.items():
        m = _CHUNKED.match(k)
        out[f"blocks.{m.group(2)}.{m.group(3)}" if m else k] = v
    return out


_HF_BLOCK = re.compile(r"^encoder\.layer\.(\d+)\.(.*)$")
_HF_BLOCK_NAMES = {
    "norm1.weight": "norm1.weight",
    "norm1.bias": "norm1.bias",
    "norm2.weight": "norm2.weight",
    "norm2.bias": "norm2.bias",
    "attention.output.dense.weight": "attn.proj.weight",
    "attention.output.dense.bias": "attn.proj.bias",
    "attention.o_proj.weight": "attn.proj.weight",
    "attention.o_proj.bias": "attn.proj.bias",
    "layer_scale1.lambda1": "ls1.gamma",
    "layer_scale2.lambda1": "ls2.gamma",
    "mlp.fc1.weight": "mlp.fc1.weight",
    "mlp.fc1.bias": "mlp.fc1.bias",
    "mlp.fc2.weight": "mlp.fc2.weight",
    "mlp.fc2.bias": "mlp.fc2.bias",
}
_HF_QKV = {  # part -> index in the fused qkv (q, k, v order, as facebookresearch's fused layer)
    "attention.attention.query": 0, "attention.attention.key": 1, "attention.attention.value": 2,
    "attention.q_proj": 0, "attention.k_proj": 1, "attention.v_proj": 2,
}
_HF_TOP = {
    "embeddings.cls_token": "cls_token",
    "embeddings.mask_token": "mask_token",
    "embeddings.position_embeddings": "pos_embed",
    "embeddings.register_tokens": "register_tokens",
    "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
    "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
    "layernorm.weight": "norm.weight",
    "layernorm.bias": "norm.bias",
}


def _from_huggingface(path: Path, sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return huggingface_to_ours(_strip_prefix(sd, "embeddings.patch_embeddings.projection.weight"), source=path)


def huggingface_to_ours(sd: Mapping[str, torch.Tensor], *, source: str | Path) -> dict[str, torch.Tensor]:
    """Hugging Face ``Dinov2Model`` names (no prefix: ``embeddings.*``, ``encoder.layer.{i}.*``, ``layernorm.*``)
    -> ours; q / k / v are concatenated into ``qkv`` ([3D, D] and [3D]). A name with no counterpart is kept as
    ``<unmapped:NAME>`` (reported as unexpected under the file's own name); a layer with only some of q / k / v
    is a DinoV2WeightsError naming ``source``."""
    out: dict[str, torch.Tensor] = {}
    qkv: dict[tuple[int, str], dict[int, torch.Tensor]] = {}
    for k, v in sd.items():
        if k in _HF_TOP:
            out[_HF_TOP[k]] = v
            continue
        m = _HF_BLOCK.match(k)
        if m is None:
            out[f"<unmapped:{k}>"] = v  # reported as unexpected, under the file's own name
            continue
        i, rest = int(m.group(1)), m.group(2)
        if rest in _HF_BLOCK_NAMES:
            out[f"blocks.{i}.{_HF_BLOCK_NAMES[rest]}"] = v
            continue
        part, _, leaf = rest.rpartition(".")
        if part in _HF_QKV and leaf in ("weight", "bias"):
            qkv.setdefault((i, leaf), {})[_HF_QKV[part]] = v
            continue
        out[f"<unmapped:{k}>"] = v
    for (i, leaf), parts in sorted(qkv.items()):
        if sorted(parts) != [0, 1, 2]:
            have = [("query", "key", "value")[j] for j in sorted(parts)]
            raise DinoV2WeightsError(source, f"encoder.layer.{i}: attention {leaf} has only {have} of "
                                     "query/key/value")
        out[f"blocks.{i}.attn.qkv.{leaf}"] = torch.cat([parts[0], parts[1], parts[2]], dim=0)
    return out


# The reverse of the tables above, to the hub names (transformers 4.x ``Dinov2Model.state_dict()``).
_OURS_TOP = {ours: hf for hf, ours in _HF_TOP.items()}
_OURS_BLOCK_NAMES = {ours: hf for hf, ours in _HF_BLOCK_NAMES.items() if not hf.startswith("attention.o_proj")}
_OURS_BLOCK = re.compile(r"^blocks\.(\d+)\.(.*)$")
_HUB_QKV = ("attention.attention.query", "attention.attention.key", "attention.attention.value")


def ours_to_huggingface(sd: Mapping[str, torch.Tensor], *, source: str | Path) -> dict[str, torch.Tensor]:
    """Our names -> the Hugging Face hub names of ``Dinov2Model`` (the reverse of :func:`huggingface_to_ours`);
    ``qkv`` ([3D, D] / [3D]) is split into query, key, value ([D, D] / [D] each, views of the input: clone
    them to store them apart). A name with no Hugging Face counterpart (LoRA factors, a chunked block) is a
    DinoV2WeightsError naming ``source`` and the names."""
    out: dict[str, torch.Tensor] = {}
    unmapped = []
    for k, v in sd.items():
        m = _OURS_BLOCK.match(k)
        if k in _OURS_TOP:
            out[_OURS_TOP[k]] = v
        elif m is not None and m.group(2) in _OURS_BLOCK_NAMES:
            out[f"encoder.layer.{m.group(1)}.{_OURS_BLOCK_NAMES[m.group(2)]}"] = v
        elif m is not None and m.group(2) in ("attn.qkv.weight", "attn.qkv.bias"):
            leaf = m.group(2).rpartition(".")[2]
            for part, piece in zip(_HUB_QKV, v.chunk(3, dim=0)):
                out[f"encoder.layer.{m.group(1)}.{part}.{leaf}"] = piece
        else:
            unmapped.append(k)
    if unmapped:
        raise DinoV2WeightsError(source, f"no Hugging Face DINOv2 name for {unmapped[:12]}")
    return out


def read_dinov2_checkpoint(path: str | Path) -> DinoV2Checkpoint:
    """Read a facebookresearch or Hugging Face DINOv2 file and convert it to our parameter names."""
    path = Path(path)
    raw = _read_raw(path)
    if any(k.endswith("embeddings.patch_embeddings.projection.weight") for k in raw):
        return DinoV2Checkpoint(str(path), HF_FORMAT, _from_huggingface(path, raw))
    if any(k.endswith("patch_embed.proj.weight") for k in raw):
        if any(k.endswith("reg_token") for k in raw) and not any(k.endswith("mask_token") for k in raw):
            raise DinoV2WeightsError(path, "looks like a timm-format DINOv2 (reg_token, no mask_token); "
                                     "use the original .pth or the transformers file")
        return DinoV2Checkpoint(str(path), FB_FORMAT, _from_facebookresearch(raw))
    raise DinoV2WeightsError(
        path, "not a DINOv2 checkpoint: neither 'patch_embed.proj.weight' (facebookresearch) nor "
        "'embeddings.patch_embeddings.projection.weight' (Hugging Face) is present"
    )


# ------------------------------------------------------------------------------------------------ loading
def load_dinov2_weights(
    model: DinoVisionTransformer,
    path: str | Path,
    *,
    interpolation: Literal["source", "keep"] = "source",
) -> DinoV2Checkpoint:
    """Load ``path`` into ``model`` strictly (every tensor by name and shape). Returns the checkpoint.

    ``interpolation="source"`` switches the model's pos-embed interpolation to the convention of the
    file's source (see the module docstring); ``"keep"`` leaves ``model.spec`` unchanged.
    """
    ckpt = read_dinov2_checkpoint(path)
    sd = dict(ckpt.state_dict)
    expected = model.state_dict()
    if "mask_token" in expected and "mask_token" not in sd:
        sd["mask_token"] = torch.zeros_like(expected["mask_token"])  # unused at inference; some exports drop it
    mismatch = diff_state_dict(expected, sd)
    if mismatch:
        raise DinoV2WeightsError(path, f"{ckpt.source_format} DINOv2 weights do not fit "
                                 f"{_describe_spec(model.spec)}: {mismatch.describe()}", mismatch)
    model.load_state_dict(sd, strict=True)
    if interpolation == "source":
        model.spec = dataclasses.replace(model.spec, **ckpt.source_interpolation())
    elif interpolation != "keep":
        raise ValueError(f"interpolation must be 'source' or 'keep', got {interpolation!r}")
    return ckpt


def spec_from_checkpoint(ckpt: DinoV2Checkpoint, *, num_heads: int | None = None) -> DinoV2Spec:
    """The architecture implied by a checkpoint's tensors. Heads are not stored: taken from the known
    variant of the same width (384 -> 6, 768 -> 12, 1024 -> 16) unless ``num_heads`` is given."""
    sd = ckpt.state_dict
    try:
        dim = int(sd["cls_token"].shape[-1])
        patch = int(sd["patch_embed.proj.weight"].shape[-1])
        grid = round((sd["pos_embed"].shape[1] - 1) ** 0.5)
        depth = 1 + max(int(k.split(".")[1]) for k in sd if k.startswith("blocks."))
        hidden = int(sd["blocks.0.mlp.fc1.weight"].shape[0])
    except (KeyError, ValueError) as exc:
        raise DinoV2WeightsError(ckpt.path, f"cannot infer the architecture ({exc!r} missing)") from exc
    if num_heads is None:
        known = {s.embed_dim: s.num_heads for s in DINOV2_SPECS.values()}
        if dim not in known:
            raise DinoV2WeightsError(ckpt.path, f"width {dim} is not a known DINOv2 variant; pass num_heads")
        num_heads = known[dim]
    return DinoV2Spec(
        embed_dim=dim, depth=depth, num_heads=num_heads, mlp_ratio=hidden / dim, patch_size=patch,
        pretrain_img_size=grid * patch, num_register_tokens=ckpt.num_register_tokens, **ckpt.source_interpolation(),
    )


def _describe_spec(spec: DinoV2Spec) -> str:
    return (
        f"DINOv2(embed_dim={spec.embed_dim}, depth={spec.depth}, heads={spec.num_heads}, patch={spec.patch_size}, "
        f"pretrain_img_size={spec.pretrain_img_size}, registers={spec.num_register_tokens})"
    )
