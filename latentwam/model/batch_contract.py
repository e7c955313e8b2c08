"""The model's input contract (both variants): the keys and shapes of a batch, checked from tensor metadata only
(no host read, so ``forward`` queues work at once and traces without a graph break), and the values of
``current_index`` (a host read: callers do it on the CPU batch, before it goes to the device).

The batch is ``cache.reader.CacheReader.get_batch``'s (docs/design.md): ``images`` uint8 (B, T, M, H, W, 3),
``features`` (B, T, M, S, D_g), ``ego_status`` (B, T, 8), ``frame_mask`` (B, T), ``command`` (B,),
``current_index`` (B,).
"""

from __future__ import annotations

from .config import ModelConfig
from .errors import ModelInputError


def check_batch_shapes(batch: dict, config: ModelConfig, *, need_features: bool) -> None:
    """Raise ModelInputError naming the first key whose presence or shape breaks the contract."""
    for key in ("images", "ego_status", "command", "current_index", "frame_mask"):
        if key not in batch:
            raise ModelInputError(key, "present", "missing")
    images = batch["images"]
    if images.ndim != 6:
        raise ModelInputError("images", "(B, T, M, H, W, 3)", str(tuple(images.shape)))
    b, t = images.shape[:2]
    if t != config.num_frames:
        raise ModelInputError("images",
                              f"T = {config.num_frames} frames (offsets {list(config.world_model.frame_offsets)})",
                              f"T = {t}", "set model.world_model.frame_offsets to the cache's offsets")
    want = {"ego_status": (b, t, config.ego.status_dim), "frame_mask": (b, t), "current_index": (b,),
            "command": (b,)}
    for key, shape in want.items():
        if tuple(batch[key].shape) != shape:
            raise ModelInputError(key, str(shape), str(tuple(batch[key].shape)))
    if need_features:
        if "features" not in batch:
            raise ModelInputError("features", "present (geometry mode needs teacher features)", "missing")
        gh, gw = config.encoder.grid_hw
        shape = (b, t, config.num_cameras, gh * gw, config.geometry.teacher_feature_dim)
        if tuple(batch["features"].shape) != shape:
            raise ModelInputError("features", f"{shape} (B, T, M, S, D_g)", str(tuple(batch["features"].shape)),
                                  "set model.geometry.teacher_feature_dim to the cache's teacher feature size")


def check_current_index(batch: dict, config: ModelConfig) -> None:
    """Every sample's ``current_index`` is the model's (offset 0 of its frame offsets)."""
    ci = batch["current_index"]
    if not bool((ci == config.current_index).all()):
        raise ModelInputError("current_index",
                              f"{config.current_index} (offset 0 in {list(config.world_model.frame_offsets)})",
                              str(ci.tolist()), "set model.world_model.frame_offsets to the cache's offsets")
