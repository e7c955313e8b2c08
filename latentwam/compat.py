"""Whether a cache fits the model: the one check of the model config against the cache's layout, run before
training, evaluation, prediction and pictures. The trainer takes everything else about the cache's contents
(camera names, resize, crop, filter) from the cache's own record instead of re-declaring it.
"""

from __future__ import annotations

from typing import Any

from cache.schema import CacheLayout

from latentwam.model.config import ModelConfig


class CacheMismatchError(ValueError):
    """The cache was built for another model/config; ``fields`` lists (config field, config value, cache value)."""

    def __init__(self, path: str, fields: list[tuple[str, Any, Any]]):
        self.path = path
        self.fields = fields
        lines = "; ".join(f"{name}: model {want!r}, cache {got!r}" for name, want, got in fields)
        super().__init__(
            f"{path}: the cache does not match the model ({lines}); rebuild the cache with the model's settings "
            f"(or, for model.* fields before training, set them to the cache's values)")


def input_record(layout: CacheLayout, attrs: dict[str, Any]) -> dict[str, Any]:
    """What a trained model learned to read, from its training cache: the camera order and the preprocessing
    record (source size, resize, crop, filter). A checkpoint keeps it, so evaluation, prediction and pictures
    refuse a cache whose views come in another order or were resized differently (the model config records
    only the camera count and crop size)."""
    return {"cameras": list(layout.cameras), "preprocess": attrs.get("preprocess")}


def check_cache_compatible(path: str, layout: CacheLayout, model: ModelConfig,
                           trained_on: dict[str, Any] | None = None, attrs: dict[str, Any] | None = None) -> None:
    """Refuse a cache whose camera count, frame offsets, crop or teacher feature size differ from the model
    config and, given the checkpoint's ``trained_on`` (``input_record`` of its training cache) and this cache's
    root ``attrs``, whose camera order or preprocessing differ from the training cache's; the error names every
    differing field with both values. Checkpoints written before the record existed are checked against the
    model config only."""
    diffs: list[tuple[str, Any, Any]] = []

    def check(name: str, want: Any, got: Any) -> None:
        if want != got:
            diffs.append((name, want, got))

    check("model.num_cameras", model.num_cameras, len(layout.cameras))
    check("model.world_model.frame_offsets", list(model.world_model.frame_offsets), list(layout.frame_offsets))
    if model.geometry.mode != "off":
        check("model.geometry.teacher_feature_dim", model.geometry.teacher_feature_dim, layout.feature_dim)
    check("model.encoder.crop_hw", list(model.encoder.crop_hw), list(layout.crop_hw))
    if trained_on is not None:
        here = input_record(layout, attrs or {})
        check("cameras of the training cache", trained_on.get("cameras"), here["cameras"])
        check("preprocessing of the training cache", trained_on.get("preprocess"), here["preprocess"])
    if diffs:
        raise CacheMismatchError(str(path), diffs)


__all__ = ["CacheMismatchError", "check_cache_compatible", "input_record"]
