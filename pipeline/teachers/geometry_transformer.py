"""The visual geometry transformer of VGGT / WorldMirror (inference only), written for this project.

Architecture (as in the released VGGT and WorldMirror code):

1. Patch embedding: a DINOv2 ViT with registers (ViT-L/14 reg4 in the released models) run completely on
   the ImageNet-normalised views; its final-normed patch tokens (N, h*w, C) are kept. Or a plain conv.
2. Per-view token layout ``[camera(1), register(R), (pose(1), ray(1)), patches(h*w)]``: with priors
   (WorldMirror) ``patch_start_idx = 1 + R + 2``, without (VGGT) ``1 + R``. The camera and register
   tokens are (1, 2, n, C) parameters: index 0 for view 0 of each sample, index 1 for the other views.
   The depth prior, when used, is added to the patch tokens (not a token).
3. 2-D RoPE (frequency 100) in every block: patches at (y+1, x+1), special tokens at (0, 0).
4. ``depth`` pairs of blocks: a frame block over (B*S, P, C) then a global block over (B, S*P, C); both
   pre-norm with qk-norm and LayerScale.
5. Output of block i: ``concat(frame_out_i, global_out_i)`` (B, S, P, 2C), raw residual stream.

Parameter names follow WorldMirror's ``VisualGeometryTransformer`` (``patch_embed.*``, ``frame_blocks.*``,
``global_blocks.*``, ``cam_token``, ``reg_token``, ``pose_embed.{0,2}``, ``ray_embed.{0,2}``,
``depth_embed.proj.2.fc{1,2}``), so its checkpoint loads by name; VGGT's names are mapped in vggt.py.
"""

from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from wamcore.nn.dinov2 import IMAGENET_MEAN, IMAGENET_STD, Block, DinoV2Spec, DinoVisionTransformer, Mlp
from wamcore.nn.rope import Rope2D, grid_positions

from .priors import normalize_depth

# Order of the prior flags, as in WorldMirror's ``cond_flags``: [camera pose, depth, intrinsics (rays)].
COND_ORDER = ("pose", "depth", "intrinsics")


@dataclass(frozen=True)
class GeometryTransformerConfig:
    """Hyper-parameters; the defaults are the released WorldMirror / VGGT-1B aggregator."""

    img_size: int = 518  # only sizes the DINOv2 pos-embed grid (37 x 37); other inputs are interpolated
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24  # number of frame/global block pairs
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    qk_norm: bool = True
    rope_freq: float = 100.0  # <= 0 disables RoPE
    init_values: float = 0.01  # LayerScale init (irrelevant once weights are loaded)
    block_norm_eps: float = 1e-5  # VGGT/WorldMirror blocks use nn.LayerNorm's default eps
    patch_embed: str = "dinov2"  # "dinov2" (DINOv2 ViT with registers, width embed_dim) or "conv"
    dino_depth: int = 24
    dino_num_heads: int = 16
    dino_mlp_ratio: float = 4.0
    dino_num_register_tokens: int = 4
    enable_cond: bool = True  # WorldMirror: pose and ray tokens + depth embedding; VGGT: False

    def __post_init__(self) -> None:
        if self.patch_embed not in ("dinov2", "conv"):
            raise ValueError(f"patch_embed must be 'dinov2' or 'conv', got {self.patch_embed!r}")
        if self.embed_dim % self.num_heads:
            raise ValueError(f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
        if self.rope_freq > 0 and (self.embed_dim // self.num_heads) % 4:
            raise ValueError(
                f"head dim {self.embed_dim // self.num_heads} must be divisible by 4 for 2-D RoPE "
                "(change embed_dim or num_heads)"
            )
        if self.patch_embed == "dinov2" and self.embed_dim % self.dino_num_heads:
            raise ValueError(f"embed_dim {self.embed_dim} is not divisible by dino_num_heads {self.dino_num_heads}")

    @property
    def patch_start_idx(self) -> int:
        return 1 + self.num_register_tokens + (2 if self.enable_cond else 0)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def field_names(cls) -> set[str]:
        return {f.name for f in fields(cls)}


class ConvPatchEmbed(nn.Module):
    """Plain patch embedding (VGGT ``patch_embed="conv"``): a patch x patch conv, tokens row-major."""

    def __init__(self, patch_size: int, in_chans: int, embed_dim: int):
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (N, C_in, H, W) -> (N, h*w, C)
        return self.proj(x).flatten(2).transpose(1, 2)


class MlpPatchEmbed(nn.Module):
    """Depth-prior embedding: pixel-unshuffle each patch, then an MLP (WorldMirror ``"conv+mlp"``).

    Parameter names: ``proj.2.fc1`` / ``proj.2.fc2`` (index 2 of the official Sequential).
    """

    def __init__(self, patch_size: int, in_chans: int, embed_dim: int):
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.ModuleDict({"2": Mlp(in_chans * patch_size**2, 4 * embed_dim, embed_dim)})

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (N, C_in, H, W) -> (N, h*w, C)
        x = F.pixel_unshuffle(x, self.patch_size)  # (N, C_in*p*p, h, w)
        return self.proj["2"](x.permute(0, 2, 3, 1)).flatten(1, 2)


def _mlp_token_embed(in_dim: int, dim: int) -> nn.Sequential:
    # Linear -> SiLU -> Linear; indices 0 and 2 are the checkpoint names.
    return nn.Sequential(nn.Linear(in_dim, dim), nn.SiLU(), nn.Linear(dim, dim))


def _autocast_off(device: torch.device):
    """Disable autocast for a region (a no-op context on devices without autocast, e.g. meta)."""
    if device.type in ("cuda", "cpu", "xpu", "mps"):
        return torch.autocast(device_type=device.type, enabled=False)
    return contextlib.nullcontext()


def _view_tokens(param: torch.Tensor, b: int, s: int) -> torch.Tensor:
    """(1, 2, n, C) -> (B*S, n, C): index 0 for view 0 of each sample, index 1 for views 1..S-1."""
    first = param[:, :1].expand(b, 1, -1, -1)
    rest = param[:, 1:].expand(b, s - 1, -1, -1)
    return torch.cat([first, rest], dim=1).reshape(b * s, *param.shape[2:])


class VisualGeometryTransformer(nn.Module):
    """Alternating frame/global attention over the views of each sample; see the module docstring."""

    _mean: torch.Tensor  # buffers (register_buffer in __init__): ImageNet mean / std
    _std: torch.Tensor
    patch_embed: DinoVisionTransformer | ConvPatchEmbed

    def __init__(self, config: GeometryTransformerConfig = GeometryTransformerConfig()):
        super().__init__()
        self.config = c = config
        self.patch_size = c.patch_size
        self.embed_dim = c.embed_dim
        self.patch_start_idx = c.patch_start_idx
        if c.patch_embed == "dinov2":
            self.patch_embed = DinoVisionTransformer(
                DinoV2Spec(
                    embed_dim=c.embed_dim,
                    depth=c.dino_depth,
                    num_heads=c.dino_num_heads,
                    mlp_ratio=c.dino_mlp_ratio,
                    patch_size=c.patch_size,
                    pretrain_img_size=c.img_size,
                    num_register_tokens=c.dino_num_register_tokens,
                    # VGGT/WorldMirror build their DINOv2 with size-based bicubic + antialias interpolation.
                    interpolate_offset=0.0,
                    interpolate_antialias=True,
                    layerscale_init=1.0,
                )
            )
        else:
            self.patch_embed = ConvPatchEmbed(c.patch_size, 3, c.embed_dim)
        if c.enable_cond:
            self.pose_embed = _mlp_token_embed(7, c.embed_dim)
            self.depth_embed = MlpPatchEmbed(c.patch_size, 1, c.embed_dim)
            self.ray_embed = _mlp_token_embed(4, c.embed_dim)
        self.rope = Rope2D(c.rope_freq) if c.rope_freq > 0 else None

        def block() -> Block:
            return Block(
                c.embed_dim, c.num_heads, c.mlp_ratio, init_values=c.init_values, qk_norm=c.qk_norm,
                eps=c.block_norm_eps,
            )

        self.frame_blocks = nn.ModuleList([block() for _ in range(c.depth)])
        self.global_blocks = nn.ModuleList([block() for _ in range(c.depth)])
        self.cam_token = nn.Parameter(torch.randn(1, 2, 1, c.embed_dim) * 1e-6)
        self.reg_token = nn.Parameter(torch.randn(1, 2, c.num_register_tokens, c.embed_dim) * 1e-6)
        self.register_buffer("_mean", torch.empty(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.empty(1, 1, 3, 1, 1), persistent=False)
        self.reset_constants()

    def reset_constants(self) -> None:
        """(Re)fill the non-persistent ImageNet constants, e.g. after ``to_empty`` from the meta device."""
        if self._mean.is_meta:
            return
        with torch.no_grad():
            self._mean.copy_(torch.tensor(IMAGENET_MEAN).view(1, 1, 3, 1, 1))
            self._std.copy_(torch.tensor(IMAGENET_STD).view(1, 1, 3, 1, 1))

    # ------------------------------------------------------------------ tokens
    def embed_patches(self, images: torch.Tensor) -> torch.Tensor:
        """(B, S, 3, H, W) RGB in [0, 1] -> (B*S, h*w, C) patch tokens (normalised inside, as the teacher)."""
        b, s, ch, hh, ww = images.shape
        if ch != 3:
            raise ValueError(f"expected 3 input channels, got {ch}")
        if hh % self.patch_size or ww % self.patch_size:
            raise ValueError(f"image size {hh}x{ww} is not a multiple of the patch size {self.patch_size}")
        x = ((images - self._mean) / self._std).reshape(b * s, ch, hh, ww)
        if isinstance(self.patch_embed, DinoVisionTransformer):
            tokens = self.patch_embed.forward_tokens(x)
            return tokens[:, self.patch_embed.num_prefix_tokens :]
        return self.patch_embed(x)

    def build_tokens(
        self,
        images: torch.Tensor,
        *,
        pose: torch.Tensor | None = None,
        rays: torch.Tensor | None = None,
        depth: torch.Tensor | None = None,
        cond_flags: tuple[int, int, int] = (0, 0, 0),
    ) -> torch.Tensor:
        """All tokens (B*S, P_total, C) in the layout of the module docstring.

        ``pose`` (B, S, 7) and ``rays`` (B, S, 4) are the prior vectors of ``priors.py``; ``depth``
        (B, S, H, W) raw z-depth. A prior is used only when its flag is 1; a flag of 1 without the prior
        is an error (WorldMirror silently uses a zero token there).
        """
        b, s, _, hh, ww = images.shape
        patches = self.embed_patches(images)  # (B*S, h*w, C)
        n, p, c = patches.shape
        cam = _view_tokens(self.cam_token, b, s).to(patches.dtype)
        reg = _view_tokens(self.reg_token, b, s).to(patches.dtype)
        if not self.config.enable_cond:
            if any(cond_flags):
                raise ValueError(f"this geometry transformer has no prior inputs, got cond_flags {list(cond_flags)}")
            return torch.cat([cam, reg, patches], dim=1)
        flags = tuple(int(f) for f in cond_flags)
        if len(flags) != 3 or any(f not in (0, 1) for f in flags):
            raise ValueError(f"cond_flags must be three 0/1 values in the order {COND_ORDER}, got {cond_flags}")
        zero_tok = patches.new_zeros(n, 1, c)
        # WorldMirror embeds the priors outside its bf16 autocast regions: keep them in float32 here too.
        with _autocast_off(patches.device):
            pose_tok = _prior_token(flags, 0, "pose", pose, self.pose_embed, 7, zero_tok)
            ray_tok = _prior_token(flags, 2, "intrinsics", rays, self.ray_embed, 4, zero_tok)
            if flags[1]:
                if depth is None:
                    raise ValueError("cond_flags[1] (depth) is 1 but no depth map was given")
                if depth.shape[-2:] != (hh, ww):
                    depth = F.interpolate(depth.reshape(n, 1, *depth.shape[-2:]).float(), size=(hh, ww),
                                          mode="bilinear")
                d = normalize_depth(depth.reshape(n, hh, ww)).unsqueeze(1)
                patches = patches + self.depth_embed(d)
        return torch.cat([cam, reg, pose_tok.to(patches.dtype), ray_tok.to(patches.dtype), patches], dim=1)

    # ----------------------------------------------------------------- forward
    def forward(
        self,
        images: torch.Tensor,
        *,
        pose: torch.Tensor | None = None,
        rays: torch.Tensor | None = None,
        depth: torch.Tensor | None = None,
        cond_flags: tuple[int, int, int] = (0, 0, 0),
        layers: tuple[int, ...] | None = None,
    ) -> list[torch.Tensor]:
        """Images (B, S, 3, H, W) in [0, 1] -> [concat(frame_i, global_i) (B, S, P_total, 2C) for i in layers].

        ``layers`` defaults to the last block only; the loop stops after the deepest requested block.
        """
        b, s, _, hh, ww = images.shape
        depth_n = self.config.depth
        layers = (depth_n - 1,) if layers is None else tuple(i % depth_n for i in layers)
        tokens = self.build_tokens(images, pose=pose, rays=rays, depth=depth, cond_flags=cond_flags)
        n, p, c = tokens.shape
        frame_rope = global_rope = None
        if self.rope is not None:
            pos = grid_positions(hh // self.patch_size, ww // self.patch_size, self.patch_start_idx, tokens.device)
            frame_rope = self.rope.tables(pos, c // self.config.num_heads)  # (P, Dh)
            global_rope = frame_rope.repeat(s)  # (S*P, Dh)
        outputs = []
        x = tokens
        for i in range(max(layers) + 1):
            x = self.frame_blocks[i](x.reshape(b * s, p, c), rope=frame_rope)
            frame_out = x.reshape(b, s, p, c)
            x = self.global_blocks[i](x.reshape(b, s * p, c), rope=global_rope)
            global_out = x.reshape(b, s, p, c)
            if i in layers:
                outputs.append(torch.cat([frame_out, global_out], dim=-1))
        return outputs

    def patch_features(self, images: torch.Tensor, **kwargs) -> torch.Tensor:
        """(B, S, h*w, 2C): the last block's concat output, patch tokens only."""
        return self(images, **kwargs)[-1][:, :, self.patch_start_idx :]


def _prior_token(flags, index: int, name: str, prior, embed, width: int, zero_tok):
    """(n, 1, C) token of the pose/intrinsics prior when ``flags[index]`` is on, else ``zero_tok``."""
    if not flags[index]:
        return zero_tok
    if prior is None:
        raise ValueError(f"cond_flags[{index}] ({name}) is 1 but no {name} prior was given")
    return embed(prior.reshape(zero_tok.shape[0], width).float()).unsqueeze(1)
