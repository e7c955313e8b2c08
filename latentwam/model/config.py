"""Typed configuration of the Latent-WAM model (the ``model:`` section of an experiment YAML).

One dataclass per component; each component receives only its own section plus the shared sizes
(``latent_dim``, number of cameras) from its builder. Values the paper states are cited by section; values
where the paper is silent carry a one-line note here and in configs/paper.yaml. Cross-field checks live in
``__post_init__`` and name the field and the fix.

Paper: Latent-WAM (arXiv 2603.24581), §3 method, §4.1 implementation details, Tables 3-6 ablations.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Literal

from cache.sample import CAMERAS, CROP_HW, FRAME_OFFSETS, NUM_COMMANDS, NUM_EGO_STATUS, NUM_TRAJECTORY_POSES
from wamcore.config import ConfigError

BackboneName = Literal["vits14", "vitb14", "vitl14", "vits14_reg4", "vitb14_reg4", "vitl14_reg4"]


@dataclass
class EncoderConfig:
    """Spatial-Aware Compressive World Encoder (SCWE, paper §3.2)."""

    backbone: BackboneName = "vitb14"
    """DINOv2 variant (§4.1: DINOv2-Base, D_e 768; Table 5 ablates "vits14")."""
    pretrained_weights: str | None = None
    """Local DINOv2 checkpoint (original ``dinov2_vit*14*_pretrain.pth`` or HF ``facebook/dinov2-*`` safetensors)."""
    depth: int | None = None
    """Override of the backbone depth (tiny models only; None = the variant's own)."""
    embed_dim: int | None = None
    """Override of the backbone width (tiny models only)."""
    num_heads: int | None = None
    """Override of the backbone heads (tiny models only)."""
    mlp_ratio: float | None = None
    """Override of the backbone MLP ratio (tiny models only)."""
    crop_hw: tuple[int, ...] = CROP_HW
    """(height, width) of the camera crops the encoder sees; must equal the cache's crop (App. B.1: 224 x 448,
    16 x 32 patches at /14)."""
    use_scene_queries: bool = True
    """Compress each camera's patch tokens into its scene queries (Table 3 'Compression'); off = the projected
    patch tokens go straight to the decoder."""
    num_scene_queries: int = 16
    """N learnable queries per camera (§4.1), not shared between cameras, shared over time."""
    projection_hidden_dim: int = 256
    """Hidden width of the D_e -> D_l MLP; paper silent: LLaVA-1.5's 2-layer GELU projector, hidden = output."""
    shared_projection: bool = True
    """One MLP for query and patch outputs (§3.2: 'an MLP that projects to D_l'); False = one MLP each."""
    lora_rank: int = 0
    """0 = full fine-tuning (the paper's choice); > 0 = LoRA on the backbone (Table 5 'LoRA'), base frozen."""
    lora_alpha: float = 16.0
    """LoRA scale numerator (scale = alpha / rank); paper silent: the common default of the PEFT library."""
    lora_targets: tuple[str, ...] = ("qkv", "proj")
    """Backbone linears that get LoRA; paper silent: attention projections as in the LoRA paper."""

    def __post_init__(self) -> None:
        if len(self.crop_hw) != 2:
            raise ConfigError(f"expected [height, width], got {list(self.crop_hw)}", key="model.encoder.crop_hw")
        h, w = self.crop_hw
        if h % 14 or w % 14:
            raise ConfigError(f"crop_hw {self.crop_hw} must be multiples of the patch size 14",
                              key="model.encoder.crop_hw")
        if self.use_scene_queries and self.num_scene_queries < 1:
            raise ConfigError("num_scene_queries must be >= 1 (or set use_scene_queries: false)",
                              key="model.encoder.num_scene_queries")
        if self.lora_rank < 0:
            raise ConfigError(f"lora_rank must be >= 0, got {self.lora_rank}", key="model.encoder.lora_rank")
        allowed = {"qkv", "proj", "fc1", "fc2"}
        bad = sorted(set(self.lora_targets) - allowed)
        if bad:
            raise ConfigError(f"unknown LoRA targets {bad}; allowed: {sorted(allowed)}",
                              key="model.encoder.lora_targets")

    @property
    def grid_hw(self) -> tuple[int, int]:
        return self.crop_hw[0] // 14, self.crop_hw[1] // 14

    def backbone_overrides(self) -> dict:
        names = ("depth", "embed_dim", "num_heads", "mlp_ratio")
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}


@dataclass
class GeometryConfig:
    """How the frozen geometry teacher's features are used (§3.2 'Geometric Alignment', Table 4)."""

    mode: Literal["distill", "concat", "off"] = "distill"
    """distill: L_align through the projector phi (the paper); concat: frozen features as extra key/value of
    the trajectory decoder (Table 4 'Concatenation'); off: no teacher features (Table 4 'w/o')."""
    teacher_feature_dim: int = 2048
    """D_g of the cached teacher features (App. B.4: WorldMirror, 2048); checked against every batch."""
    projector_hidden_dim: int = 2048
    """Width of phi's hidden layers; paper silent: REPA's alignment projector (hidden 2048)."""
    projector_depth: int = 3
    """Linear layers in phi (D_l -> hidden -> ... -> D_g, SiLU); paper silent: REPA's 3-layer projector."""

    def __post_init__(self) -> None:
        if self.teacher_feature_dim < 1:
            raise ConfigError("teacher_feature_dim must be >= 1", key="model.geometry.teacher_feature_dim")
        if self.projector_depth < 1:
            raise ConfigError("projector_depth must be >= 1", key="model.geometry.projector_depth")


@dataclass
class DecoderConfig:
    """A stack of transformer decoder layers (self-attention, cross-attention, FFN)."""

    num_layers: int = 4
    """§4.1: 4 layers for both the DLWM and the trajectory decoder."""
    num_heads: int = 8
    """§4.1: 8 heads; width is the latent dim D_l = 256."""
    ffn_dim: int = 1024
    """§4.1: FFN dimension 1024."""
    dropout: float = 0.0
    """Paper silent; no dropout (the EMA target and the L1 imitation loss are the regularisers)."""
    norm_first: bool = True
    """Paper silent ('standard Transformer decoder'); pre-norm, the stable default of modern decoders."""


@dataclass
class WorldModelConfig(DecoderConfig):
    """Dynamic Latent World Model (DLWM, §3.3)."""

    enabled: bool = True
    """Table 3 'World Model'; off = no DLWM, no EMA target, only the current frame is encoded."""
    frame_offsets: tuple[int, ...] = FRAME_OFFSETS
    """Frames of a sample in 0.5 s steps (§4.1: T = 4; Table 6 ablates (0, 8) and (-3,-2,-1,0,2,4,6,8)).
    Must equal the cache's offsets; the frame with offset 0 is the current frame."""
    rope_bases: tuple[float, ...] = (50.0, 10.0, 100.0)
    """§3.3: 3D-RoPE frequencies (bases) for time t, camera m, token n."""
    rope_dims: tuple[int, ...] | None = None
    """Head-dim split (t, m, n), each even, summing to the head dim; None = 2*floor(Dh/6) for t and m, the rest
    for n (Dh 32 -> 10, 10, 12: no dimension left un-rotated, the widest part on the axis with most positions)."""
    query_time_index: Literal["target", "context"] = "target"
    """Time index of the future queries of block i; paper silent: 'target' = i + 1, the frame it predicts
    (so every visible key is at least one step earlier); 'context' = i, its newest visible frame."""

    def __post_init__(self) -> None:
        # (fixed-length tuples are declared tuple[X, ...] and checked here)
        if len(self.rope_bases) != 3 or any(b <= 1.0 for b in self.rope_bases):
            raise ConfigError(f"expected 3 bases > 1 for (t, m, n), got {list(self.rope_bases)}",
                              key="model.world_model.rope_bases")
        if self.rope_dims is not None and len(self.rope_dims) != 3:
            raise ConfigError(f"expected 3 sizes for (t, m, n), got {list(self.rope_dims)}",
                              key="model.world_model.rope_dims")


@dataclass
class EgoConfig:
    """Ego status encoder (§3.3 'World latent status aggregation') and ego decoders (§3.3 'Ego status supervision')."""

    status_dim: int = NUM_EGO_STATUS
    """[command one-hot (4), vx, vy, ax, ay] (cache.sample's ego-status layout)."""
    num_commands: int = NUM_COMMANDS
    """left, forward, right, unknown (NAVSIM driving_command)."""
    activation: Literal["gelu", "relu", "silu"] = "gelu"
    """Activation of the one-layer ego encoder; paper silent ('a single-layer MLP'): GELU as in the backbone."""
    supervision: bool = True
    """Table 3 'Ego Status': command/velocity/acceleration decoders on the predicted ego tokens (L_ego)."""
    decoder_hidden_dim: int = 256
    """Hidden width of each 2-layer ego decoder MLP; paper silent: D_l."""


@dataclass
class TrajectoryConfig(DecoderConfig):
    """Trajectory decoder (§3.4)."""

    num_candidates: int = 4
    """K, one candidate per driving command (§3.4); the current command's candidate is the plan."""
    num_poses: int = NUM_TRAJECTORY_POSES
    """n_p poses (x, y, heading) at 0.5 s steps over 4 s (§3.4, NAVSIM)."""
    head_hidden_dim: int = 256
    """Hidden width of the pose MLP ('a lightweight MLP'); paper silent: D_l."""
    pose_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Multipliers of the head's (x, y, heading) outputs; paper silent. Poses at 4 s are tens of metres: a scale
    of that order lets a short run reach them (for Adam, a larger step size of the head's last layer)."""

    def __post_init__(self) -> None:
        if len(self.pose_scale) != 3 or not all(float(v) > 0 for v in self.pose_scale):
            raise ConfigError(f"must be three positive numbers (x, y, heading), got {list(self.pose_scale)}",
                              key="model.trajectory.pose_scale")
        self.pose_scale = tuple(float(v) for v in self.pose_scale)  # type: ignore[assignment]


@dataclass
class EmaConfig:
    """EMA target encoder (§3.3 'Causal world model prediction')."""

    momentum_start: float = 0.996
    """Paper silent on values; I-JEPA / BYOL start value."""
    momentum_end: float = 1.0
    """Reached at the last training step."""
    schedule: Literal["cosine", "linear", "constant"] = "cosine"
    """BYOL cosine ramp 1 - (1 - m0)(cos(pi k/K) + 1)/2; 'linear' is I-JEPA's."""

    def __post_init__(self) -> None:
        for name in ("momentum_start", "momentum_end"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"must be in [0, 1], got {v}", key=f"model.ema.{name}")


@dataclass
class ReleasedConfig:
    """The public Latent-WAM release's own architecture values (``model.variant: released``).

    The released variant also reads, with their usual meaning: latent_dim, num_cameras, encoder.backbone /
    pretrained_weights / depth / embed_dim / num_heads / mlp_ratio / crop_hw / num_scene_queries,
    geometry.mode (distill) and teacher_feature_dim, world_model.frame_offsets / num_layers / num_heads /
    ffn_dim / dropout, trajectory.num_layers / num_heads / ffn_dim / dropout / num_candidates / num_poses,
    ego.status_dim / num_commands, and the ema section. The paper variant's other options do not apply to it.
    """

    projector_hidden_dim: int = 1024
    """Hidden width of the release's dino_projector (D_e -> 1024 -> LN -> GELU -> D_l -> LN)."""
    geometry_hidden_dim: int = 1024
    """Hidden width of the release's geometry_projector (D_l -> 1024 -> LN -> GELU -> D_g)."""
    head_hidden_dim: int = 1024
    """Hidden width of the release's trajectory-head MLPs and of its mode encoder."""
    ego_head_hidden_dim: int = 1024
    """Hidden width of the release's command / velocity / acceleration decoders."""
    rope_bases: tuple[float, ...] = (10.0, 10.0, 100.0)
    """The release's 3D-RoPE bases for (time, view, token) (its time base is 10, not the paper's 50)."""
    rope_dims: tuple[int, ...] = (8, 8, 16)
    """The release's split of the 32-d world-model head into (time, view, token) parts, rotated separately."""
    key_time_indices: tuple[int, ...] = (1, 4, 8)
    """RoPE time of the key/value frames 0..T-2: the release uses NAVSIM frame index + 1 in 0.5 s steps."""
    query_time_indices: tuple[int, ...] = (4, 8, 12)
    """RoPE time of the future-query blocks (predicting frames 1..T-1), same convention."""
    attention_mask: Literal["block_diagonal", "block_causal"] = "block_diagonal"
    """World-model mask: the released weights were trained block_diagonal (block i sees only frame i);
    block_causal (blocks <= i) is a later option of the release."""
    image_transform: Literal["none", "hf_processor"] = "none"
    """none: /255 and ImageNet mean/std of the cached crop. The release's Hugging Face DINOv2 processor turns a
    raw 1920x1080 frame into exactly such a crop (Pillow bicubic to 455x256, centre crop 448x224: a cache built
    with ``--resize-filter pil_bicubic``), and its v1 cache, the released weights' one, holds raw frames.
    hf_processor: that processor applied to the crop itself, as the release's model code does to whatever it
    is given (Pillow resize of the short side to 256, crop back: the middle 392x196 zoomed 8/7); for a parity
    check against the release's forward on crops, not for the released weights."""

    def __post_init__(self) -> None:
        for name in ("projector_hidden_dim", "geometry_hidden_dim", "head_hidden_dim", "ego_head_hidden_dim"):
            if getattr(self, name) < 1:
                raise ConfigError(f"must be >= 1, got {getattr(self, name)}", key=f"model.released.{name}")
        if len(self.rope_bases) != 3 or any(b <= 0.0 for b in self.rope_bases):
            raise ConfigError(f"expected 3 positive bases for (time, view, token), got {list(self.rope_bases)}",
                              key="model.released.rope_bases")
        self.rope_bases = tuple(float(b) for b in self.rope_bases)
        if len(self.rope_dims) != 3 or any(d % 2 or d < 2 for d in self.rope_dims):
            raise ConfigError(f"expected 3 even sizes >= 2 for (time, view, token), got {list(self.rope_dims)}",
                              key="model.released.rope_dims")
        if len(self.key_time_indices) != len(self.query_time_indices):
            raise ConfigError(f"key_time_indices {list(self.key_time_indices)} and query_time_indices "
                              f"{list(self.query_time_indices)} must have one entry per predicted frame each",
                              key="model.released.query_time_indices")


# Options of the paper variant that the released variant does not have (its own are under model.released).
PAPER_ONLY_FIELDS: dict[str, tuple[str, ...]] = {
    "encoder": ("use_scene_queries", "projection_hidden_dim", "shared_projection", "lora_rank", "lora_alpha",
                "lora_targets"),
    "geometry": ("projector_hidden_dim", "projector_depth"),
    "world_model": ("enabled", "norm_first", "rope_bases", "rope_dims", "query_time_index"),
    "ego": ("activation", "supervision", "decoder_hidden_dim"),
    "trajectory": ("norm_first", "head_hidden_dim", "pose_scale"),
}
RELEASED_FRAME_OFFSETS = (-3, 0, 4, 8)
"""The release's frames (-1.5, 0, +2, +4 s); its RoPE time indices are defined for exactly these."""


@dataclass
class ModelConfig:
    """The whole Latent-WAM model."""

    variant: Literal["paper", "released"] = "paper"
    """paper: the model built from the paper alone; released: the public Latent-WAM release's architecture
    (loads its weights; its own options are under model.released)."""
    latent_dim: int = 256
    """D_l (§4.1), the width of scene tokens, ego token, DLWM and trajectory decoder."""
    num_cameras: int = len(CAMERAS)
    """M, the cache's camera count (§4.1: CAM_L0, CAM_F0, CAM_R0); the views come in the cache's order."""
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    ego: EgoConfig = field(default_factory=EgoConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    ema: EmaConfig = field(default_factory=EmaConfig)
    released: ReleasedConfig = field(default_factory=ReleasedConfig)

    def __post_init__(self) -> None:
        self._check_variant_options()
        if self.variant == "released":
            self._check_released()
            return
        wm = self.world_model
        offsets = wm.frame_offsets
        if 0 not in offsets:
            raise ConfigError(f"frame_offsets {list(offsets)} must contain 0 (the current frame)",
                              key="model.world_model.frame_offsets")
        if list(offsets) != sorted(set(offsets)):
            raise ConfigError(f"frame_offsets {list(offsets)} must be strictly increasing",
                              key="model.world_model.frame_offsets")
        if wm.enabled and len(offsets) < 2:
            raise ConfigError("the world model needs at least 2 frames; add offsets or set "
                              "model.world_model.enabled=false", key="model.world_model.frame_offsets")
        if wm.enabled and not self.encoder.use_scene_queries:
            raise ConfigError("the world model predicts compressed scene tokens (paper §3.3); set "
                              "model.world_model.enabled=false or model.encoder.use_scene_queries=true",
                              key="model.world_model.enabled")
        if self.ego.supervision and not wm.enabled:
            raise ConfigError("ego supervision decodes the world model's predicted ego tokens; set "
                              "model.ego.supervision=false or model.world_model.enabled=true",
                              key="model.ego.supervision")
        self._check_heads()
        head_dim = self.latent_dim // wm.num_heads
        dims = self.rope_dims()
        if sum(dims) != head_dim or any(d % 2 or d < 2 for d in dims):
            raise ConfigError(f"rope_dims {list(dims)} must be three even sizes >= 2 summing to the head dim "
                              f"{head_dim} (latent_dim / num_heads)", key="model.world_model.rope_dims")
        self._check_candidates()

    def _check_heads(self) -> None:
        """Both variants: the latent width splits into each decoder's heads."""
        for name, dec in (("world_model", self.world_model), ("trajectory", self.trajectory)):
            if self.latent_dim % dec.num_heads:
                raise ConfigError(f"latent_dim {self.latent_dim} is not divisible by num_heads {dec.num_heads}",
                                  key=f"model.{name}.num_heads")

    def _check_candidates(self) -> None:
        """Both variants: one trajectory candidate per driving command (§3.4; the command selects the plan)."""
        if self.trajectory.num_candidates != self.ego.num_commands:
            raise ConfigError(f"num_candidates {self.trajectory.num_candidates} must equal the number of driving "
                              f"commands {self.ego.num_commands} (one candidate per command, §3.4)",
                              key="model.trajectory.num_candidates")

    def _check_variant_options(self) -> None:
        """Each variant's options are at their defaults under the other variant (compared with the dataclass
        defaults), so that a setting never silently does nothing."""
        if self.variant == "released":
            for section, names in PAPER_ONLY_FIELDS.items():
                value, default = getattr(self, section), type(getattr(self, section))()
                for name in names:
                    if getattr(value, name) != getattr(default, name):
                        raise ConfigError(
                            f"{getattr(value, name)!r} is an option of the paper variant; the released variant has its "
                            "own options under model.released (remove it, or set model.variant=paper)",
                            key=f"model.{section}.{name}")
            return
        default_released = ReleasedConfig()
        for f in fields(ReleasedConfig):
            if getattr(self.released, f.name) != getattr(default_released, f.name):
                raise ConfigError(f"{getattr(self.released, f.name)!r} is used only by the released variant; set "
                                  "model.variant=released or remove it", key=f"model.released.{f.name}")

    def _check_released(self) -> None:
        """Cross-field checks of the released variant (the release's architecture fixes these)."""
        rel, wm = self.released, self.world_model
        if self.geometry.mode != "distill":
            raise ConfigError(f"the released variant always distils the teacher's features (got "
                              f"{self.geometry.mode!r}); set model.geometry.mode=distill", key="model.geometry.mode")
        if self.encoder.backbone.endswith("_reg4"):
            raise ConfigError(f"the release's backbone is a Hugging Face Dinov2Model without register tokens; "
                              f"use a plain variant (e.g. vitb14), not {self.encoder.backbone!r}",
                              key="model.encoder.backbone")
        if tuple(wm.frame_offsets) != RELEASED_FRAME_OFFSETS:
            raise ConfigError(f"the released variant's RoPE time indices are defined for frame offsets "
                              f"{list(RELEASED_FRAME_OFFSETS)}, got {list(wm.frame_offsets)}; set "
                              f"model.world_model.frame_offsets to {list(RELEASED_FRAME_OFFSETS)}",
                              key="model.world_model.frame_offsets")
        if len(rel.key_time_indices) != self.num_frames - 1:
            raise ConfigError(f"expected {self.num_frames - 1} time indices (one per predicted frame), got "
                              f"{list(rel.key_time_indices)}", key="model.released.key_time_indices")
        self._check_heads()
        head_dim = self.latent_dim // wm.num_heads
        if sum(rel.rope_dims) != head_dim:
            raise ConfigError(f"rope_dims {list(rel.rope_dims)} must sum to the world model's head dim {head_dim} "
                              f"(latent_dim / model.world_model.num_heads)", key="model.released.rope_dims")
        self._check_candidates()

    @property
    def current_index(self) -> int:
        """Index of offset 0 within the sample's frames."""
        return self.world_model.frame_offsets.index(0)

    @property
    def num_frames(self) -> int:
        return len(self.world_model.frame_offsets)

    @property
    def tokens_per_frame(self) -> int:
        """World status length: M x N scene tokens + 1 ego token (§3.3), or M x S patches + 1 uncompressed."""
        h, w = self.encoder.grid_hw
        per_cam = self.encoder.num_scene_queries if self.encoder.use_scene_queries else h * w
        return self.num_cameras * per_cam + 1

    def rope_dims(self) -> tuple[int, int, int]:
        if self.world_model.rope_dims is not None:
            t, m, n = self.world_model.rope_dims  # checked to be three in __post_init__
            return (t, m, n)
        head_dim = self.latent_dim // self.world_model.num_heads
        part = 2 * (head_dim // 6)
        return part, part, head_dim - 2 * part
