"""The Latent-WAM model (paper §3): SCWE encoder, world status, DLWM with an EMA target, ego decoders and the
command-selected trajectory decoder.

Input: the batch of ``cache.reader.CacheReader.get_batch`` (docs/design.md) as torch tensors on the model's
device: ``images`` uint8 (B, T, M, 224, 448, 3), ``features`` float16 (B, T, M, S, D_g), ``ego_status``
(B, T, 8), ``frame_mask`` bool (B, T), ``command`` long (B,), ``current_index`` long (B,) (and, for the losses,
``trajectory`` (B, 8, 3)). Frames are 0-based; with the paper's offsets (-3, 0, +4, +8) the current frame is
index 1, the DLWM reads frames 0..2 and predicts frames 1..3.
"""

from __future__ import annotations

import copy
from itertools import chain

import torch
from torch import nn

from latentwam.teacher_features import teacher_features
from wamcore.nn.dinov2 import DinoVisionTransformer

from .batch_contract import check_batch_shapes, check_current_index
from .blocks import MLP
from .config import ModelConfig
from .encoder import SceneEncoder
from .errors import ModelInputError
from .released import ReleasedLatentWAM
from .trainable import compile_vit_blocks, decay_param_groups, ema_update_
from .trajectory import TrajectoryDecoder
from .world_model import DynamicLatentWorldModel, EgoDecoders, EgoEncoder


class LatentWAM(nn.Module):
    """Latent-WAM. ``forward(batch)`` for training, ``plan(batch)`` for inference (current frame only)."""

    def __init__(self, config: ModelConfig, *, load_weights: bool = True):
        super().__init__()
        self.config = config
        d = config.latent_dim
        self.encoder = SceneEncoder(
            config.encoder, latent_dim=d, num_cameras=config.num_cameras,
            patch_outputs=config.geometry.mode == "distill", load_weights=load_weights,
        )
        self.ego_encoder = EgoEncoder(config.ego, latent_dim=d)
        geo = config.geometry
        self.geometric_projector = (
            MLP(d, geo.projector_hidden_dim, geo.teacher_feature_dim, depth=geo.projector_depth, act="silu")
            if geo.mode == "distill" else None
        )
        # Table 4 "Concatenation": frozen teacher features of the current frame, projected to D_l, as extra
        # key/value tokens of the trajectory decoder (paper silent on where; the planner is what they feed).
        self.geometry_kv = nn.Linear(geo.teacher_feature_dim, d) if geo.mode == "concat" else None
        self.world_model = None
        self.ego_decoders = None
        self.target_encoder: SceneEncoder | None = None
        self.target_ego_encoder: EgoEncoder | None = None
        if config.world_model.enabled:
            self.world_model = DynamicLatentWorldModel(
                config.world_model, latent_dim=d, num_cameras=config.num_cameras,
                tokens_per_camera=self.encoder.num_scene_queries, rope_dims=config.rope_dims(),
            )
            if config.ego.supervision:
                self.ego_decoders = EgoDecoders(config.ego, latent_dim=d)
            # EMA target (§3.3): same architecture as the online SCWE + ego encoder, no gradients.
            self.target_encoder = copy.deepcopy(self.encoder).requires_grad_(False)
            self.target_ego_encoder = copy.deepcopy(self.ego_encoder).requires_grad_(False)
        self.trajectory_decoder = TrajectoryDecoder(config.trajectory, latent_dim=d)

    @property
    def backbone(self) -> DinoVisionTransformer:
        """The DINOv2 backbone of the online encoder (both variants have one: visualize counts its blocks)."""
        return self.encoder.backbone

    @property
    def predicts_ego_status(self) -> bool:
        """Whether ``forward`` returns the ego decoders' outputs (``ego_command_logits``, ...)."""
        return self.ego_decoders is not None

    # ------------------------------------------------------------------------------------------------ input

    def check_batch(self, batch: dict, *, training: bool = True) -> None:
        """The whole input contract of ``forward`` (``training``) or ``plan``, including the values of
        ``current_index`` (a
        host read): call it on the CPU batch (as the evaluation does), not inside a step on the device. The
        trainer checks the cache's frame offsets once at setup instead (``check_cache_compatible``), which fixes
        every sample's current index."""
        need = self.config.geometry.mode != "off" if training else self.geometry_kv is not None
        self._check_batch(batch, need_features=need)
        check_current_index(batch, self.config)

    def _check_batch(self, batch: dict, *, need_features: bool) -> None:
        """Keys and shapes only (``batch_contract.check_batch_shapes``: tensor metadata, no host read)."""
        check_batch_shapes(batch, self.config, need_features=need_features)

    def _world_status(self, enc: dict, ego_status: torch.Tensor, ego_encoder: EgoEncoder) -> torch.Tensor:
        """Encoder outputs of B*T' frames + ego status (B, T', 8) -> world status (B, T', L, D_l)."""
        b, t = ego_status.shape[:2]
        scene = enc["scene_tokens"] if "scene_tokens" in enc else enc["patch_tokens"]  # (B*T', M, N, D)
        scene = scene.reshape(b, t, -1, scene.shape[-1])  # (B, T', M*N, D), camera-major
        ego = ego_encoder(ego_status.to(ego_encoder.proj.weight.dtype))  # (B, T', D)
        return torch.cat([scene, ego.to(scene.dtype).unsqueeze(2)], dim=2)  # ego token last

    def _planner_memory(self, world_status_now: torch.Tensor, batch: dict) -> torch.Tensor:
        """(B, L, D_l) current world status, plus projected frozen teacher tokens in 'concat' mode."""
        if self.geometry_kv is None:
            return world_status_now
        feats = teacher_features(batch, self.config.current_index)  # (B, M, S, D_g)
        geo = self.geometry_kv(feats.flatten(1, 2).to(self.geometry_kv.weight.dtype))  # (B, M*S, D_l)
        return torch.cat([world_status_now, geo.to(world_status_now.dtype)], dim=1)

    # ---------------------------------------------------------------------------------------------- forward

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        """Training forward.

        Returns a dict with
            ``trajectory`` (B, n_p, 3): candidate of the current command; ``trajectory_candidates`` (B, K, n_p, 3);
            ``geometry_pred`` (B, T', M, S, D_g) = phi(X) and ``geometry_frames`` (T',) long, the frames it
            covers (distill mode);
            ``world_pred`` (B, T-1, L, D_l) predictions of frames 1..T-1, ``world_target`` (same, EMA, no grad),
            ``world_valid`` (B, T-1) bool (world model on);
            ``ego_command_logits`` (B, T-1, 4), ``ego_velocity`` (B, T-1, 2), ``ego_acceleration`` (B, T-1, 2)
            (ego supervision on).
        With the world model off only the current frame is encoded (T' = 1); otherwise all T frames (T' = T).
        """
        self._check_batch(batch, need_features=self.config.geometry.mode != "off")
        images, ego_status = batch["images"], batch["ego_status"]
        b, t, m = images.shape[:3]
        cur = self.config.current_index
        first = 0 if self.world_model is not None else cur
        last = t if self.world_model is not None else cur + 1
        frames = images[:, first:last]  # (B, T', M, H, W, 3)
        enc = self.encoder(frames.flatten(0, 1), return_patches=self.geometric_projector is not None)
        world = self._world_status(enc, ego_status[:, first:last], self.ego_encoder)  # (B, T', L, D)

        out: dict[str, torch.Tensor] = {}
        candidates, plan = self.trajectory_decoder(self._planner_memory(world[:, cur - first], batch), batch["command"])
        out["trajectory"] = plan
        out["trajectory_candidates"] = candidates
        if self.geometric_projector is not None:
            patches = enc["patch_tokens"]  # (B*T', M, S, D_l)
            out["geometry_pred"] = self.geometric_projector(patches).view(b, last - first, m, patches.shape[2], -1)
            out["geometry_frames"] = torch.arange(first, last, device=images.device)
        if self.world_model is not None:
            pred, valid = self.world_model(world, batch["frame_mask"].bool())
            out["world_pred"] = pred
            out["world_valid"] = valid
            target_encoder, target_ego_encoder = self._targets()
            with torch.no_grad():
                tgt = target_encoder(images[:, 1:].flatten(0, 1), return_patches=False)
                out["world_target"] = self._world_status(tgt, ego_status[:, 1:], target_ego_encoder).detach()
            if self.ego_decoders is not None:
                out.update(self.ego_decoders(pred[:, :, -1]))  # predicted ego tokens of frames 1..T-1
        return out

    def plan(self, batch: dict, *, attention_layers: int = 0) -> dict[str, torch.Tensor]:
        """Inference: SCWE on the current frame's M views + ego encoder + trajectory decoder only.

        Returns ``trajectory`` (B, n_p, 3), ``trajectory_candidates`` (B, K, n_p, 3) and, with
        ``attention_layers = k > 0``, ``attention`` (B, M, k, heads, N, h, w): scene-query -> patch attention of
        the last k encoder blocks of the current frame (paper Fig. 4); the trajectory is the same either way.
        """
        self._check_batch(batch, need_features=self.geometry_kv is not None)
        cur = self.config.current_index
        return self._plan_frame(batch["images"][:, cur], batch["ego_status"][:, cur], batch["command"], batch,
                                attention_layers=attention_layers)

    def plan_current(self, images: torch.Tensor, ego_status: torch.Tensor,
                     command: torch.Tensor) -> dict[str, torch.Tensor]:
        """``plan`` from the current frame alone, for an agent that has no other frames: ``images`` uint8
        (B, M, H, W, 3) in the model's camera order, ``ego_status`` (B, 8) in the sample contract's layout,
        ``command`` long (B,). Not for 'concat' geometry (it needs the teacher's features of the frame)."""
        cfg = self.config
        if self.geometry_kv is not None:
            raise ModelInputError("features", "not needed: model.geometry.mode 'off' or 'distill'",
                                  "model.geometry.mode 'concat' plans from teacher features too")
        want = (cfg.num_cameras, *cfg.encoder.crop_hw, 3)
        if images.ndim != 5 or tuple(images.shape[1:]) != want:
            raise ModelInputError("images", f"(B, {', '.join(map(str, want))})", str(tuple(images.shape)))
        b = images.shape[0]
        if tuple(ego_status.shape) != (b, cfg.ego.status_dim):
            raise ModelInputError("ego_status", str((b, cfg.ego.status_dim)), str(tuple(ego_status.shape)))
        if tuple(command.shape) != (b,):
            raise ModelInputError("command", str((b,)), str(tuple(command.shape)))
        return self._plan_frame(images, ego_status, command, {})

    def _plan_frame(self, images: torch.Tensor, ego_status: torch.Tensor, command: torch.Tensor, batch: dict, *,
                    attention_layers: int = 0) -> dict[str, torch.Tensor]:
        """SCWE on one frame's views (B, M, H, W, 3) + ego encoder on its status (B, 8) + trajectory decoder."""
        enc = self.encoder(images, attention_layers=attention_layers, return_patches=False)
        world = self._world_status(enc, ego_status[:, None], self.ego_encoder)  # (B, 1, L, D)
        candidates, plan = self.trajectory_decoder(self._planner_memory(world[:, 0], batch), command)
        out = {"trajectory": plan, "trajectory_candidates": candidates}
        if attention_layers:
            out["attention"] = enc["attention"]
        return out

    @torch.no_grad()
    def attention_maps(self, batch: dict, *, num_layers: int = 1, all_frames: bool = False) -> torch.Tensor:
        """Scene-query -> patch attention (B, T', M, k, heads, N, h, w) of the last k encoder blocks, for the
        current frame (T' = 1) or all frames (paper App. D.2 shows consecutive frames)."""
        self._check_batch(batch, need_features=False)
        images = batch["images"]
        cur = self.config.current_index
        frames = images if all_frames else images[:, cur : cur + 1]
        enc = self.encoder(frames.flatten(0, 1), attention_layers=num_layers, return_patches=False)
        return enc["attention"].unflatten(0, frames.shape[:2])

    # ------------------------------------------------------------------------------------------------- EMA

    def _targets(self) -> tuple[SceneEncoder, EgoEncoder]:
        """The EMA target encoders; they exist exactly when the world model does."""
        if self.target_encoder is None or self.target_ego_encoder is None:
            raise AssertionError("the EMA target encoders exist only with the world model enabled")
        return self.target_encoder, self.target_ego_encoder

    def _ema_pairs(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        online: list[torch.Tensor] = list(chain(self.encoder.parameters(), self.ego_encoder.parameters()))
        target_encoder, target_ego_encoder = self._targets()
        target: list[torch.Tensor] = list(chain(target_encoder.parameters(), target_ego_encoder.parameters()))
        return target, online

    def update_ema(self, momentum: float) -> None:
        """target <- momentum * target + (1 - momentum) * online, for the SCWE and the ego encoder.

        Call after each optimiser step; a no-op without world model (there is no target)."""
        if self.target_encoder is None:
            return
        ema_update_(*self._ema_pairs(), momentum)

    @torch.no_grad()
    def reset_target(self) -> None:
        """Copy the online encoder into the target (e.g. after loading backbone weights into the online one)."""
        if self.target_encoder is None:
            return
        target, online = self._ema_pairs()
        torch._foreach_copy_(target, online)

    def compile_blocks(self, *, backend: str = "inductor") -> None:
        """torch.compile every ViT block in place, fullgraph (``trainable.compile_vit_blocks``)."""
        compile_vit_blocks(self, backend=backend)

    # ----------------------------------------------------------------------------------------- optimisation

    def optimizer_param_groups(self, weight_decay: float) -> list[dict]:
        """Trainable parameters in two AdamW groups (``trainable.decay_param_groups``): position embedding,
        learnable tokens and queries not decayed."""
        return decay_param_groups(self.named_parameters(), weight_decay,
                                  ("pos_embed", "cls_token", "register_tokens", "queries"))


# Either variant (``model.variant``): the trainer, evaluation and the agent use only their shared interface.
LatentWAMModel = LatentWAM | ReleasedLatentWAM


def build_model(config: ModelConfig, *, device: str | torch.device | None = None,
                load_weights: bool = True) -> LatentWAMModel:
    """Build the model of ``config.variant`` (paper: ``LatentWAM``; released: ``ReleasedLatentWAM``) on
    ``device`` ("meta" builds instantly without memory or weights, for summaries)."""
    if device is not None and torch.device(device).type == "meta":
        load_weights = False
    cls = ReleasedLatentWAM if config.variant == "released" else LatentWAM
    if device is None:
        return cls(config, load_weights=load_weights)
    with torch.device(device):
        return cls(config, load_weights=load_weights)
