"""Whether a cache fits the model: the one check of the model config against the cache's layout, run before
training, evaluation, prediction and pictures. The trainer takes everything else about the cache's contents
(camera names, resize, crop, filter) from the cache's own record instead of re-declaring it.
"""

from __future__ import annotations

from typing import Any

from cache.schema import CacheLayout

from latentwam.errors import LatentWAMError
from latentwam.model.config import ModelConfig


class CacheMismatchError(LatentWAMError):
    """The cache was built for another model/config; ``fields`` lists (config field, config value, cache value)."""

    def __init__(self, path: str, fields: list[tuple[str, Any, Any]]):
        self.path = path
        self.fields = fields
        lines = "; ".join(f"{name}: model {want!r}, cache {got!r}" for name, want, got in fields)
        super().__init__(
            f"{path}: the cache does not match the model ({lines}); rebuild the cache with the model's settings "
            f"(or, for model.* fields before training, set them to the cache's values)")


class NoTeacherFeaturesError(LatentWAMError):
    """A cache built without a teacher (``wam-cache build --teacher none``) was given to a run that reads
    teacher features (geometry distillation, or the 'concat' ablation); the message names the cache, the reason
    and the fix."""

    def __init__(self, path: str, message: str):
        self.path = path
        super().__init__(f"{path}: {message}")


TEACHER_IDENTITY = ("name", "weights_sha256", "layer", "config")
"""The fields of a cache's ``teacher`` record that decide what its features mean: two caches of the same
feature size from another teacher, other weights, another layer or another teacher config hold features a
model trained on one cannot read from the other."""


def teacher_identity(attrs: dict[str, Any]) -> dict[str, Any] | None:
    """The identity fields (``TEACHER_IDENTITY``) of a cache's ``teacher`` attribute; None when it has none."""
    teacher = attrs.get("teacher")
    if not isinstance(teacher, dict):
        return None
    return {k: teacher.get(k) for k in TEACHER_IDENTITY}


def input_record(layout: CacheLayout, attrs: dict[str, Any]) -> dict[str, Any]:
    """What a trained model learned to read, from its training cache: the camera order, the preprocessing
    record (source size, resize, crop, filter) and the teacher's identity. A checkpoint keeps it, so resuming,
    evaluation, prediction and pictures refuse a cache whose views come in another order, were resized
    differently or whose features come from another teacher (the model config records only the camera count,
    crop size and feature size)."""
    return {"cameras": list(layout.cameras), "preprocess": attrs.get("preprocess"),
            "teacher": teacher_identity(attrs)}


def _flat(value: Any, prefix: str) -> dict[str, Any]:
    if isinstance(value, dict):
        return {k: v for key, item in value.items() for k, v in _flat(item, f"{prefix}.{key}").items()}
    return {prefix: value}


def _teacher_difference(trained: dict[str, Any], here: dict[str, Any]) -> tuple[str, str] | None:
    """Both teachers described by their name and the identity fields that differ, or None when they agree.
    A weights sha256 only one of them recorded (``compute_sha256=false``) is not a difference."""
    a, b = _flat(trained, "teacher"), _flat(here, "teacher")
    differ = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)
              and not (k == "teacher.weights_sha256" and None in (a.get(k), b.get(k)))]
    if not differ:
        return None

    def describe(t: dict[str, Any]) -> str:
        return (f"{t.get('teacher.name')} ("
                + ", ".join(f"{k.removeprefix('teacher.')}={t.get(k)!r}" for k in differ) + ")")

    return describe(a), describe(b)


def check_cache_compatible(path: str, layout: CacheLayout, model: ModelConfig,
                           trained_on: dict[str, Any] | None = None, attrs: dict[str, Any] | None = None) -> None:
    """Refuse a cache whose camera count, frame offsets, crop or teacher feature size differ from the model
    config and, given the checkpoint's ``trained_on`` (``input_record`` of its training cache) and this cache's
    root ``attrs``, whose camera order, preprocessing or teacher (name, weights sha256, layer, config; with the
    geometry branch on) differ from the training cache's; the error names every differing field with both
    values. Checkpoints written before a record existed are checked against what they record. A cache without
    features (built with --teacher none) has no feature size or teacher to compare; ``check_teacher_features``
    refuses it where features would be read."""
    diffs: list[tuple[str, Any, Any]] = []

    def check(name: str, want: Any, got: Any) -> None:
        if want != got:
            diffs.append((name, want, got))

    check("model.num_cameras", model.num_cameras, len(layout.cameras))
    check("model.world_model.frame_offsets", list(model.world_model.frame_offsets), list(layout.frame_offsets))
    # A cache without features (--teacher none) has no feature size or teacher to compare: evaluation,
    # prediction and pictures never read features, and training that would is refused by check_teacher_features.
    features = model.geometry.mode != "off" and layout.features
    if features:
        check("model.geometry.teacher_feature_dim", model.geometry.teacher_feature_dim, layout.feature_dim)
    check("model.encoder.crop_hw", list(model.encoder.crop_hw), list(layout.crop_hw))
    if trained_on is not None:
        here = input_record(layout, attrs or {})
        check("cameras of the training cache", trained_on.get("cameras"), here["cameras"])
        check("preprocessing of the training cache", trained_on.get("preprocess"), here["preprocess"])
        # The features are read only with the geometry branch on; checkpoints before the record have none.
        if features and trained_on.get("teacher") and here["teacher"]:
            differ = _teacher_difference(trained_on["teacher"], here["teacher"])
            if differ:
                diffs.append(("teacher of the training cache", *differ))
    if diffs:
        raise CacheMismatchError(str(path), diffs)


def check_teacher_features(path: str, layout: CacheLayout, model: ModelConfig, align_weight: float) -> None:
    """Refuse to train on a cache without teacher features (built with ``--teacher none``) when the model
    reads them: geometry distillation (``model.geometry.mode`` distill, whose L_align has weight
    ``align_weight``: the branch reads the features at any weight) or the 'concat' ablation (features as
    input). With ``model.geometry.mode=off`` such a cache trains."""
    if layout.features or model.geometry.mode == "off":
        return
    if model.geometry.mode == "distill" and align_weight > 0:
        why = (f"geometry distillation (model.geometry.mode=distill, L_align with loss.align_weight={align_weight}) "
               "needs teacher features")
    elif model.geometry.mode == "distill":
        why = (f"model.geometry.mode=distill reads teacher features (for L_align, even at loss.align_weight="
               f"{align_weight})")
    else:
        why = f"model.geometry.mode={model.geometry.mode} feeds teacher features to the model"
    raise NoTeacherFeaturesError(str(path), f"the cache was built with --teacher none (no teacher features) and {why}; "
                                 "set model.geometry.mode=off to train without them, or build the cache with a "
                                 "teacher")


__all__ = ["CacheMismatchError", "NoTeacherFeaturesError", "TEACHER_IDENTITY", "check_cache_compatible",
           "check_teacher_features", "input_record", "teacher_identity"]
