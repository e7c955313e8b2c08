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
        lines = "; ".join(f"{name}: config {want!r}, cache {got!r}" for name, want, got in fields)
        super().__init__(
            f"{path}: the cache does not match the config ({lines}); rebuild the cache with matching settings "
            f"or set these config fields to the cache's values")


def check_cache_compatible(path: str, layout: CacheLayout, model: ModelConfig) -> None:
    """Refuse a cache whose camera count, frame offsets, crop or teacher feature size differ from the model
    config; the error names every differing config field with its value and the cache's."""
    diffs: list[tuple[str, Any, Any]] = []

    def check(name: str, want: Any, got: Any) -> None:
        if want != got:
            diffs.append((name, want, got))

    check("model.num_cameras", model.num_cameras, len(layout.cameras))
    check("model.world_model.frame_offsets", list(model.world_model.frame_offsets), list(layout.frame_offsets))
    if model.geometry.mode != "off":
        check("model.geometry.teacher_feature_dim", model.geometry.teacher_feature_dim, layout.feature_dim)
    check("model.encoder.crop_hw", list(model.encoder.crop_hw), list(layout.crop_hw))
    if diffs:
        raise CacheMismatchError(str(path), diffs)


__all__ = ["CacheMismatchError", "check_cache_compatible"]
