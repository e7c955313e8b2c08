"""The released variant (``model.variant: released``): the public Latent-WAM release's architecture.

Its state dict at full size against the release's documented key list (meta device), forward/backward on a
tiny model (shapes, gradients, EMA), the world model's block masks and 3D-RoPE, plan vs forward vs the
release-named entries, the Pillow-exact preprocessing, and the config rules of the two variants."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import math

import numpy as np
import pytest
import torch

from latentwam.model import ReleasedLatentWAM, build_model
from latentwam.model.config import (
    EncoderConfig,
    GeometryConfig,
    ModelConfig,
    ReleasedConfig,
    TrajectoryConfig,
    WorldModelConfig,
)
from latentwam.model.released import (
    apply_release_rope,
    release_mask,
    release_pixels,
    release_positions,
    release_rope_tables,
    rotate_half_parts,
)
from wamcore.config import ConfigError, from_dict, to_dict
from wamcore.nn.dinov2 import IMAGENET_MEAN, IMAGENET_STD
from wamcore.nn.pil_resize import pil_resize, resize_planar, vertical_first
from test_model import make_batch  # a batch shaped like CacheReader.get_batch

Image = pytest.importorskip("PIL.Image")
# Pillow 13 changed the pass order of some downscales (wamcore/nn/pil_resize.py): reproduce the installed one.
ORDER = "pillow13" if int(importlib.metadata.version("Pillow").split(".")[0]) >= 13 else "horizontal_first"


def tiny_config(crop_hw: tuple[int, int] = (56, 112), **released) -> ModelConfig:
    """A released-variant model small enough for the CPU: 2-block 64-wide ViT, 4 scene queries per view,
    latent 64 with 2 heads of 32 (the release's 8|8|16 RoPE split still applies)."""
    rel = {"projector_hidden_dim": 64, "geometry_hidden_dim": 64, "head_hidden_dim": 64, "ego_head_hidden_dim": 64,
           **released}
    return ModelConfig(
        variant="released", latent_dim=64,
        encoder=EncoderConfig(backbone="vits14", depth=2, embed_dim=64, num_heads=2, mlp_ratio=2.0,
                              crop_hw=crop_hw, num_scene_queries=4),
        geometry=GeometryConfig(teacher_feature_dim=48),
        world_model=WorldModelConfig(num_layers=2, num_heads=2, ffn_dim=128),
        trajectory=TrajectoryConfig(num_layers=2, num_heads=2, ffn_dim=128),
        released=ReleasedConfig(**rel),
    )


@pytest.fixture(scope="module")
def tiny_model() -> ReleasedLatentWAM:
    torch.manual_seed(0)
    model = build_model(tiny_config())
    assert isinstance(model, ReleasedLatentWAM)
    return model.eval()


# ------------------------------------------------------------------------------------ the release's keys


def release_keys() -> dict[str, tuple[int, ...]]:
    """The release's 221 non-backbone tensors and shapes, written from its documented architecture."""
    d, f, e = 256, 1024, 768
    keys: dict[str, tuple[int, ...]] = {"scene_embeds": (1, 4, 3, 16, e)}

    def linear(name: str, out_dim: int, in_dim: int) -> None:
        keys[f"{name}.weight"], keys[f"{name}.bias"] = (out_dim, in_dim), (out_dim,)

    def norm(name: str, dim: int) -> None:
        keys[f"{name}.weight"], keys[f"{name}.bias"] = (dim,), (dim,)

    linear("dino_projector.0", f, e), norm("dino_projector.1", f), linear("dino_projector.4", d, f)
    norm("dino_projector.5", d)
    linear("geometry_projector.0", f, d), norm("geometry_projector.1", f), linear("geometry_projector.3", 2048, f)
    linear("status_encoder", d, 8)
    keys["waypoint_mode_ref.weight"] = (32, d)
    linear("mode_encoder.0", f, d), linear("mode_encoder.2", d, f)
    keys["keyval_embedding.weight"] = (49, d)
    keys["trajectory_queries.weight"] = (32, d)
    keys["world_queries.weight"] = (147, d)
    for i in range(4):
        p = f"trajectory_decoder.layers.{i}"
        for attn in ("self_attn", "multihead_attn"):
            keys[f"{p}.{attn}.in_proj_weight"], keys[f"{p}.{attn}.in_proj_bias"] = (3 * d, d), (3 * d,)
            linear(f"{p}.{attn}.out_proj", d, d)
        linear(f"{p}.linear1", f, d), linear(f"{p}.linear2", d, f)
        for n in (1, 2, 3):
            norm(f"{p}.norm{n}", d)
    linear("trajectory_head._mlp.0", f, d), linear("trajectory_head._mlp.2", 3, f)
    linear("trajectory_head._cls_mlp.0", f, d), linear("trajectory_head._cls_mlp.2", 1, f)
    for j in range(4):
        p = f"temporal_world_model.future_decoder.layers.{j}"
        for attn in ("self_attn", "cross_attn"):
            for proj in ("q_proj", "k_proj", "v_proj", "out_proj"):
                linear(f"{p}.{attn}.{proj}", d, d)
        linear(f"{p}.linear1", f, d), linear(f"{p}.linear2", d, f)
        for n in (1, 2, 3):
            norm(f"{p}.norm{n}", d)
    for head, out_dim in (("cmd_decoder", 4), ("velocity_decoder", 2), ("acceleration_decoder", 2)):
        linear(f"ego_status_decoder.{head}.0", f, d), linear(f"ego_status_decoder.{head}.2", out_dim, f)
    return keys


def hf_backbone_shapes() -> dict[str, tuple[int, ...]]:
    """The release's 223 ``vision_encoder.*`` tensors (Hugging Face Dinov2Model names, dinov2-base)."""
    d, p = 768, "vision_encoder."
    keys = {f"{p}embeddings.cls_token": (1, 1, d), f"{p}embeddings.mask_token": (1, d),
            f"{p}embeddings.position_embeddings": (1, 1370, d),
            f"{p}embeddings.patch_embeddings.projection.weight": (d, 3, 14, 14),
            f"{p}embeddings.patch_embeddings.projection.bias": (d,),
            f"{p}layernorm.weight": (d,), f"{p}layernorm.bias": (d,)}
    for n in range(12):
        layer = f"{p}encoder.layer.{n}."
        for name in ("attention.attention.query", "attention.attention.key", "attention.attention.value",
                     "attention.output.dense"):
            keys[f"{layer}{name}.weight"], keys[f"{layer}{name}.bias"] = (d, d), (d,)
        keys[f"{layer}mlp.fc1.weight"], keys[f"{layer}mlp.fc1.bias"] = (4 * d, d), (4 * d,)
        keys[f"{layer}mlp.fc2.weight"], keys[f"{layer}mlp.fc2.bias"] = (d, 4 * d), (d,)
        for name in ("norm1.weight", "norm1.bias", "norm2.weight", "norm2.bias", "layer_scale1.lambda1",
                     "layer_scale2.lambda1"):
            keys[f"{layer}{name}"] = (d,)
    return keys


@pytest.mark.slow
def test_full_size_state_dict_is_the_releases():
    model = build_model(ModelConfig(variant="released"), device="meta")
    assert isinstance(model, ReleasedLatentWAM)
    sd = model.state_dict()
    ours = {k: tuple(v.shape) for k, v in sd.items() if not k.startswith(("vision_encoder.", "target_vision_encoder."))}
    expected = release_keys()
    assert len(expected) == 221
    assert ours == expected
    # The backbone: our facebookresearch names, the same tensors in all as the release's 223 HF keys.
    hf = hf_backbone_shapes()
    assert len(hf) == 223 and len(expected) + len(hf) == 444
    backbone = {k: v for k, v in sd.items() if k.startswith("vision_encoder.")}
    assert "vision_encoder.blocks.0.attn.qkv.weight" in backbone
    assert sum(v.numel() for v in backbone.values()) == sum(math.prod(s) for s in hf.values()) == 86_580_480
    target = {k.removeprefix("target_"): tuple(v.shape) for k, v in sd.items() if k.startswith("target_")}
    assert target == {k: tuple(v.shape) for k, v in backbone.items()}
    # The release's total (its four world-model copies counted separately), from its file's 444 tensors.
    public = sum(v.numel() for k, v in sd.items() if not k.startswith("target_"))
    assert public - sum(v.numel() for v in backbone.values()) + sum(math.prod(s) for s in hf.values()) == 100_494_860
    # One world-model layer registered four times: 26 tensors, listed under layers.0..3.
    layers = model.temporal_world_model.future_decoder.layers
    assert all(layer is layers[0] for layer in layers)
    assert len(list(model.temporal_world_model.parameters())) == 26
    # transformers' pos-embed interpolation (size-based bicubic, no antialias), whatever the variant's spec
    assert model.vision_encoder.spec.interpolate_offset == 0.0 and not model.vision_encoder.spec.interpolate_antialias


def test_world_model_copies_share_storage(tiny_model):
    sd = tiny_model.state_dict()
    prefix = "temporal_world_model.future_decoder.layers."
    names = [k.removeprefix(prefix + "0.") for k in sd if k.startswith(prefix + "0.")]
    assert len(names) == 26
    for name in names:
        ptrs = {sd[f"{prefix}{j}.{name}"].data_ptr() for j in range(2)}
        assert len(ptrs) == 1, name


# ------------------------------------------------------------------------------------- forward, backward


def test_forward_backward_outputs_and_gradients():
    torch.manual_seed(1)
    cfg = tiny_config()
    model = build_model(cfg).train()
    b, t, m = 2, cfg.num_frames, cfg.num_cameras
    batch = make_batch(cfg, b)
    out = model(batch)
    length, d, s = cfg.tokens_per_frame, cfg.latent_dim, math.prod(cfg.encoder.grid_hw)
    shapes = {"trajectory": (b, 8, 3), "trajectory_candidates": (b, 4, 8, 3), "mode_logits": (b, 4),
              "geometry_pred": (b, t, m, s, 48), "geometry_frames": (t,), "world_pred": (b, t - 1, length, d),
              "world_target": (b, t - 1, length, d), "world_valid": (b, t - 1), "ego_command_logits": (b, t - 1, 4),
              "ego_velocity": (b, t - 1, 2), "ego_acceleration": (b, t - 1, 2)}
    assert {k: tuple(v.shape) for k, v in out.items()} == shapes
    assert all(torch.isfinite(v.float()).all() for v in out.values())
    assert out["geometry_frames"].tolist() == list(range(t)) and out["world_valid"].all()
    assert not out["world_target"].requires_grad
    heading = out["trajectory_candidates"][..., 2]
    assert heading.abs().max() <= math.pi
    assert torch.equal(out["trajectory"], out["trajectory_candidates"][torch.arange(b), batch["command"]])
    sum(v.float().sum() for k, v in out.items() if v.is_floating_point() and v.requires_grad).backward()
    for name, p in model.named_parameters():
        if name.startswith("target_vision_encoder.") or name == "vision_encoder.mask_token":
            assert p.grad is None, name
        else:
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert model.scene_embeds.grad is not None and (model.scene_embeds.grad.flatten(2).abs().sum(-1) > 0).all()


def test_bf16_autocast_forward_backward_keeps_the_exact_pixels():
    torch.manual_seed(4)
    cfg = tiny_config()
    model = build_model(cfg).train()
    batch = make_batch(cfg, 1, seed=3)
    crops = batch["images"].flatten(0, 2)
    exact = release_pixels(crops, cfg.encoder.crop_hw, "hf_processor")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(release_pixels(crops, cfg.encoder.crop_hw, "hf_processor"), exact)  # float64: not cast
        out = model(batch)
    assert out["trajectory"].dtype == torch.bfloat16
    loss = sum(v.float().mean() for v in out.values() if v.is_floating_point() and v.requires_grad)
    assert torch.isfinite(loss)
    loss.backward()
    qkv = model.vision_encoder.blocks[0].attn.qkv.weight.grad
    assert qkv is not None and torch.isfinite(qkv).all() and qkv.abs().sum() > 0


def test_ema_moves_only_the_target_backbone():
    torch.manual_seed(2)
    model = build_model(tiny_config())
    assert isinstance(model, ReleasedLatentWAM)
    online = dict(model.vision_encoder.named_parameters())
    assert all(torch.equal(online[n], p) for n, p in model.target_vision_encoder.named_parameters())
    with torch.no_grad():
        for p in model.vision_encoder.parameters():
            p.add_(1.0)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    model.update_ema(0.75)
    for name, p in model.named_parameters():
        if name.startswith("target_vision_encoder."):
            src = before[name.removeprefix("target_")]
            torch.testing.assert_close(p, 0.75 * before[name] + 0.25 * src)
            assert not torch.equal(p, before[name]), name
        else:
            assert torch.equal(p, before[name]), name
    model.reset_target()
    assert all(torch.equal(online[n], p) for n, p in model.target_vision_encoder.named_parameters())
    with pytest.raises(ValueError, match="momentum"):
        model.update_ema(1.5)


def test_optimizer_groups_cover_every_trainable_parameter_once(tiny_model):
    decay, no_decay = tiny_model.optimizer_param_groups(0.05)
    ids = [id(p) for p in decay["params"] + no_decay["params"]]
    trainable = [p for p in tiny_model.parameters() if p.requires_grad]
    assert sorted(ids) == sorted(id(p) for p in trainable) and len(set(ids)) == len(ids)
    names = {id(p): n for n, p in tiny_model.named_parameters()}
    assert {names[id(p)] for p in no_decay["params"]} >= {"scene_embeds", "world_queries.weight",
                                                          "trajectory_queries.weight", "vision_encoder.pos_embed"}
    assert all(p.ndim >= 2 for p in decay["params"])


# --------------------------------------------------------------------------------- world model: mask, RoPE


@pytest.mark.parametrize("kind", ["block_diagonal", "block_causal"])
def test_world_model_block_masks(kind):
    torch.manual_seed(3)
    model = build_model(tiny_config(attention_mask=kind)).eval()
    assert isinstance(model, ReleasedLatentWAM)
    twm = model.temporal_world_model
    length, d = model.config.tokens_per_frame, model.config.latent_dim
    queries = model.world_queries.weight.detach()[None]
    memory = torch.randn(1, 3 * length, d)
    with torch.no_grad():
        base = twm(queries, memory).view(3, length, d)
        for j in range(3):
            changed = memory.clone()
            changed[:, j * length : (j + 1) * length] += 1.0
            new = twm(queries, changed).view(3, length, d)
            moved = [not torch.equal(new[i], base[i]) for i in range(3)]
            assert moved == [i == j if kind == "block_diagonal" else i >= j for i in range(3)], (j, moved)
    mask = release_mask(3, 2, kind, torch.device("cpu"))
    allowed = (mask == 0).int().tolist()
    blocks = [i // 2 for i in range(6)]
    assert allowed == [[int(kb == qb if kind == "block_diagonal" else kb <= qb) for kb in blocks] for qb in blocks]


def test_images_of_key_frame_reach_only_its_block(tiny_model):
    cfg = tiny_model.config
    batch = make_batch(cfg, 1, seed=4)
    with torch.no_grad():
        base = tiny_model(batch)
        changed = dict(batch, images=batch["images"].clone())
        changed["images"][:, 0] = 255 - changed["images"][:, 0]  # key frame 0 (block 0 reads it)
        new = tiny_model(changed)
    moved = [not torch.equal(new["world_pred"][:, i], base["world_pred"][:, i]) for i in range(3)]
    assert moved == [True, False, False]
    assert torch.equal(new["world_target"], base["world_target"])  # targets are frames 1..3


def test_world_valid_follows_the_mask():
    frame_mask = torch.tensor([[False, True, True, True], [True, False, True, True]])
    for kind, want in (("block_diagonal", [[False, True, True], [False, False, True]]),
                       ("block_causal", [[False, True, True], [False, True, True]])):
        model = build_model(tiny_config(attention_mask=kind), device="meta")
        assert isinstance(model, ReleasedLatentWAM)
        assert model._world_valid(frame_mask).tolist() == want, kind


def test_rope_is_relative_and_split_8_8_16_rotate_half():
    g = torch.Generator().manual_seed(0)
    dims, bases = (8, 8, 16), (10.0, 10.0, 100.0)
    q = torch.randn(1, 2, 5, 32, generator=g)
    k = torch.randn(1, 2, 5, 32, generator=g)
    pq, pk = torch.randint(0, 13, (5, 3), generator=g), torch.randint(0, 13, (5, 3), generator=g)

    def scores(pq: torch.Tensor, pk: torch.Tensor) -> torch.Tensor:
        return (apply_release_rope(q, *release_rope_tables(pq, dims, bases), dims)
                * apply_release_rope(k, *release_rope_tables(pk, dims, bases), dims)).sum(-1)

    shift = torch.tensor([4, 0, 0])  # along the time axis
    torch.testing.assert_close(scores(pq + shift, pk + shift), scores(pq, pk), rtol=0, atol=1e-4)
    assert (scores(pq + shift, pk) - scores(pq, pk)).abs().max() > 1e-2
    # a hand-computed case: dims (2, 2, 4), position (t, v, s) = (1, 2, 3), base 10 for the token part
    x = torch.arange(1.0, 9.0).view(1, 1, 1, 8)
    cos, sin = release_rope_tables(torch.tensor([[1, 2, 3]]), (2, 2, 4), (10.0, 10.0, 10.0))
    f = 10.0 ** -0.5  # the token part's second frequency
    c, s_ = math.cos, math.sin
    want = [1 * c(1) - 2 * s_(1), 2 * c(1) + 1 * s_(1), 3 * c(2) - 4 * s_(2), 4 * c(2) + 3 * s_(2),
            5 * c(3) - 7 * s_(3), 6 * c(3 * f) - 8 * s_(3 * f), 7 * c(3) + 5 * s_(3), 8 * c(3 * f) + 6 * s_(3 * f)]
    torch.testing.assert_close(apply_release_rope(x, cos, sin, (2, 2, 4)).flatten(), torch.tensor(want))
    assert rotate_half_parts(torch.arange(8.0), (2, 2, 4)).tolist() == [-1, 0, -3, 2, -6, -7, 4, 5]
    # the release's tables: time/view inv_freq 10^-(0, .25, .5, .75), token 100^-(k/8), duplicated halves
    cos, _ = release_rope_tables(torch.tensor([[1, 1, 1]]), dims, bases)
    inv = 10.0 ** -(torch.arange(4) / 4.0)
    torch.testing.assert_close(cos[0, :8], torch.cat([inv, inv]).cos())
    inv = 100.0 ** -(torch.arange(8) / 8.0)
    torch.testing.assert_close(cos[0, 16:], torch.cat([inv, inv]).cos())


def test_rope_positions_are_status_first_view_major():
    pos = release_positions((1, 4, 8), 3, 16, torch.device("cpu"))
    assert pos.shape == (147, 3)
    assert pos[0].tolist() == [1, 0, 0] and pos[1].tolist() == [1, 1, 1] and pos[16].tolist() == [1, 1, 16]
    assert pos[17].tolist() == [1, 2, 1] and pos[48].tolist() == [1, 3, 16] and pos[49].tolist() == [4, 0, 0]
    assert pos[-1].tolist() == [8, 3, 16]


# ------------------------------------------------------------------------------------- plan and release


def test_plan_current_equals_plan_and_the_commands_candidate(tiny_model):
    cfg = tiny_model.config
    batch = make_batch(cfg, 3, seed=5)
    cur = cfg.current_index
    with torch.no_grad():
        plan = tiny_model.plan(batch)
        alone = tiny_model.plan_current(batch["images"][:, cur], batch["ego_status"][:, cur], batch["command"])
        train = tiny_model(batch)
    assert torch.equal(plan["trajectory"], alone["trajectory"])
    assert torch.equal(plan["trajectory"], plan["trajectory_candidates"][torch.arange(3), batch["command"]])
    torch.testing.assert_close(plan["trajectory_candidates"], train["trajectory_candidates"], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(plan["mode_logits"], train["mode_logits"], rtol=1e-4, atol=1e-5)
    maps = tiny_model.plan(batch, attention_layers=1)["attention"]
    gh, gw = cfg.encoder.grid_hw
    assert maps.shape == (3, cfg.num_cameras, 1, 2, cfg.encoder.num_scene_queries, gh, gw)
    assert tiny_model.attention_maps(batch, all_frames=True).shape == (3, cfg.num_frames, *maps.shape[1:])


def test_release_entries_agree_with_forward_and_plan(tiny_model):
    cfg = tiny_model.config
    batch = make_batch(cfg, 2, seed=6)
    b, t, m = batch["images"].shape[:3]
    s = math.prod(cfg.encoder.grid_hw)
    teacher = torch.randn(b, t, m, 7 + s, cfg.geometry.teacher_feature_dim)
    with torch.no_grad():
        out = tiny_model(batch)
        rel = tiny_model.forward_release(batch["images"], batch["ego_status"], teacher)
        plan = tiny_model.plan(batch)
        cur = cfg.current_index
        pred = tiny_model.predict_release(batch["images"][:, cur], batch["ego_status"][:, cur])
    names = {"trajectory": "trajectory", "all_trajectories": "trajectory_candidates", "mode_logits": "mode_logits",
             "geometry_feature_align": "geometry_pred", "wm_next_latent": "world_pred",
             "gt_next_latent": "world_target", "cmd_pred": "ego_command_logits", "velocity_pred": "ego_velocity",
             "acceleration_pred": "ego_acceleration"}
    assert set(rel) == {*names, "geometry_feature_gt"}
    for theirs, ours in names.items():
        assert torch.equal(rel[theirs], out[ours]), theirs
    assert torch.equal(rel["geometry_feature_gt"], teacher[..., 7:, :])
    assert torch.equal(pred["trajectory"], plan["trajectory"])
    assert torch.equal(pred["all_trajectories"], plan["trajectory_candidates"])


def test_pretrained_backbone_is_loaded_into_both_encoders(tmp_path):
    from wamcore.nn.dinov2 import build_dinov2

    cfg = tiny_config()
    torch.manual_seed(123)
    ref = build_dinov2(cfg.encoder.backbone, **cfg.encoder.backbone_overrides())
    path = tmp_path / "dinov2_tiny_pretrain.pth"
    torch.save(ref.state_dict(), path)
    encoder = dataclasses.replace(cfg.encoder, pretrained_weights=str(path))
    model = build_model(dataclasses.replace(cfg, encoder=encoder))
    assert isinstance(model, ReleasedLatentWAM)
    for name, p in ref.state_dict().items():
        assert torch.equal(model.vision_encoder.state_dict()[name], p), name
        assert torch.equal(model.target_vision_encoder.state_dict()[name], p), name
    assert model.vision_encoder.spec.interpolate_offset == 0.0  # a .pth would switch the paper model to 0.1


def test_batch_mismatches_are_model_input_errors(tiny_model):
    from latentwam.model import ModelInputError

    cfg = tiny_model.config
    batch = make_batch(cfg, 1)
    with pytest.raises(ModelInputError, match="features"):
        tiny_model(dict(batch, features=batch["features"][..., :7]))
    with pytest.raises(ModelInputError, match="images"):
        tiny_model.plan(dict(batch, images=batch["images"][..., :28, :, :]))
    with pytest.raises(ModelInputError, match="current_index"):
        tiny_model.check_batch(dict(batch, current_index=torch.zeros(1, dtype=torch.long)))
    with pytest.raises(ModelInputError, match="ego_status"):
        tiny_model.predict_release(batch["images"][:, 1], batch["ego_status"][:, 1, :4])


# ------------------------------------------------------------------------------------------ preprocessing


SIZES = [((224, 448), (256, 512)), ((1080, 1920), (256, 455)), ((37, 23), (91, 64)), ((90, 40), (17, 35)),
         ((64, 96), (20, 90)), ((31, 77), (30, 12)), ((5, 3), (1, 1)), ((50, 70), (50, 33))]


@pytest.mark.parametrize(("src", "dst"), SIZES)
def test_pil_resize_is_bit_identical_to_pillow(src, dst):
    rng = np.random.default_rng(sum(src) + sum(dst))
    img = rng.integers(0, 256, size=(*src, 3), dtype=np.uint8)
    img[: src[0] // 2] = (img[: src[0] // 2] > 127) * 255  # hard edges: the clipping at 0 and 255 matters
    ref = np.asarray(Image.fromarray(img).resize((dst[1], dst[0]), Image.BICUBIC))
    got = pil_resize(torch.from_numpy(img), dst, order=ORDER)
    assert got.dtype == torch.uint8 and np.array_equal(got.numpy(), ref)


def test_pil_resize_random_sizes_and_pass_order():
    rng = np.random.default_rng(7)
    vertical = 0
    for _ in range(40):
        src = tuple(int(v) for v in rng.integers(2, 60, size=2))
        dst = tuple(int(v) for v in rng.integers(1, 80, size=2))
        img = rng.integers(0, 256, size=(*src, 1), dtype=np.uint8)
        ref = np.asarray(Image.fromarray(img[..., 0]).resize((dst[1], dst[0]), Image.BICUBIC))
        got = pil_resize(torch.from_numpy(img), dst, order=ORDER)
        assert np.array_equal(got[..., 0].numpy(), ref), (src, dst)
        vertical += vertical_first(src, dst, ORDER)
    assert vertical > 0 or ORDER == "horizontal_first"  # the vertical-first rule was exercised
    # crop = the same pixels as resizing and slicing
    img = torch.from_numpy(rng.integers(0, 256, size=(3, 40, 30), dtype=np.uint8))
    full = resize_planar(img, (70, 20))
    torch.testing.assert_close(resize_planar(img, (70, 20), crop=(5, 3, 50, 11)), full[:, 5:55, 3:14], rtol=0, atol=0)


def test_hf_processor_equals_pillow_resize_crop_and_normalise():
    rng = np.random.default_rng(8)
    crops = rng.integers(0, 256, size=(2, 224, 448, 3), dtype=np.uint8)
    got = release_pixels(torch.from_numpy(crops), (224, 448), "hf_processor")
    mean, std = np.array(IMAGENET_MEAN, dtype=np.float32), np.array(IMAGENET_STD, dtype=np.float32)
    for crop, pixels in zip(crops, got):
        resized = np.asarray(Image.fromarray(crop).resize((512, 256), Image.BICUBIC))  # shorter side 256
        x = (resized[16:240, 32:480].astype(np.float64) * (1 / 255)).astype(np.float32)  # centre crop, rescale
        want = ((x - mean) / std).transpose(2, 0, 1)
        assert pixels.dtype == torch.float32 and np.array_equal(pixels.numpy(), want)
    plain = release_pixels(torch.from_numpy(crops), (224, 448), "none")
    x = (crops.astype(np.float64) * (1 / 255)).astype(np.float32)
    assert np.array_equal(plain.numpy(), ((x - mean) / std).transpose(0, 3, 1, 2))


def test_hf_processor_equals_transformers_processor():
    """Where transformers' PIL DINOv2 (Bit) processor is installed: the same float32 pixel values, also for a
    raw 1080x1920 camera frame (resized to 256x455 and cropped at (16, 3), as the release's processor does)."""
    bit = pytest.importorskip("transformers.models.bit.image_processing_pil_bit")
    proc = bit.BitImageProcessorPil(
        do_resize=True, size={"shortest_edge": 256}, resample=3, do_center_crop=True,
        crop_size={"height": 224, "width": 448}, do_rescale=True, rescale_factor=1 / 255, do_normalize=True,
        image_mean=list(IMAGENET_MEAN), image_std=list(IMAGENET_STD))
    rng = np.random.default_rng(9)
    for shape in ((224, 448), (1080, 1920)):
        imgs = rng.integers(0, 256, size=(1, *shape, 3), dtype=np.uint8)
        ref = proc(images=list(imgs), return_tensors="pt")["pixel_values"]
        assert torch.equal(release_pixels(torch.from_numpy(imgs), (224, 448), "hf_processor"), ref), shape


# ------------------------------------------------------------------------------------------------ config


PAPER_DEFAULTS = {
    "latent_dim": 256, "num_cameras": 3,
    "encoder": {"backbone": "vitb14", "pretrained_weights": None, "depth": None, "embed_dim": None,
                "num_heads": None, "mlp_ratio": None, "crop_hw": [224, 448], "use_scene_queries": True,
                "num_scene_queries": 16, "projection_hidden_dim": 256, "shared_projection": True, "lora_rank": 0,
                "lora_alpha": 16.0, "lora_targets": ["qkv", "proj"]},
    "geometry": {"mode": "distill", "teacher_feature_dim": 2048, "projector_hidden_dim": 2048, "projector_depth": 3},
    "world_model": {"num_layers": 4, "num_heads": 8, "ffn_dim": 1024, "dropout": 0.0, "norm_first": True,
                    "enabled": True, "frame_offsets": [-3, 0, 4, 8], "rope_bases": [50.0, 10.0, 100.0],
                    "rope_dims": None, "query_time_index": "target"},
    "ego": {"status_dim": 8, "num_commands": 4, "activation": "gelu", "supervision": True, "decoder_hidden_dim": 256},
    "trajectory": {"num_layers": 4, "num_heads": 8, "ffn_dim": 1024, "dropout": 0.0, "norm_first": True,
                   "num_candidates": 4, "num_poses": 8, "head_hidden_dim": 256, "pose_scale": [1.0, 1.0, 1.0]},
    "ema": {"momentum_start": 0.996, "momentum_end": 1.0, "schedule": "cosine"},
}


def test_paper_variant_defaults_are_unchanged():
    released = {"projector_hidden_dim": 1024, "geometry_hidden_dim": 1024, "head_hidden_dim": 1024,
                "ego_head_hidden_dim": 1024, "rope_bases": [10.0, 10.0, 100.0], "rope_dims": [8, 8, 16],
                "key_time_indices": [1, 4, 8], "query_time_indices": [4, 8, 12], "attention_mask": "block_diagonal",
                "image_transform": "none"}
    assert to_dict(ModelConfig()) == {**PAPER_DEFAULTS, "variant": "paper", "released": released}
    assert type(build_model(ModelConfig(), device="meta")).__name__ == "LatentWAM"


@pytest.mark.parametrize("key", ["encoder.use_scene_queries", "encoder.lora_rank", "encoder.projection_hidden_dim",
                                 "encoder.shared_projection", "geometry.projector_hidden_dim",
                                 "geometry.projector_depth", "world_model.norm_first", "world_model.rope_bases",
                                 "world_model.rope_dims", "world_model.query_time_index", "world_model.enabled",
                                 "trajectory.norm_first", "trajectory.head_hidden_dim", "trajectory.pose_scale",
                                 "ego.activation", "ego.supervision", "ego.decoder_hidden_dim"])
def test_paper_only_options_are_refused_by_the_released_variant(key):
    values = {"use_scene_queries": False, "lora_rank": 4, "projection_hidden_dim": 128, "shared_projection": False,
              "projector_hidden_dim": 512, "projector_depth": 2, "norm_first": False, "rope_bases": [10, 10, 100],
              "rope_dims": [8, 8, 16], "query_time_index": "context", "enabled": False, "head_hidden_dim": 64,
              "pose_scale": [10.0, 10.0, 1.0], "activation": "relu", "supervision": False, "decoder_hidden_dim": 64}
    section, name = key.split(".")
    with pytest.raises(ConfigError, match=rf"model\.{key}: .*model\.released"):
        from_dict(ModelConfig, {"variant": "released", section: {name: values[name]}}, prefix="model")


def test_released_options_are_refused_by_the_paper_variant_and_checked():
    with pytest.raises(ConfigError, match=r"model\.released\.attention_mask: .*variant=released"):
        from_dict(ModelConfig, {"released": {"attention_mask": "block_causal"}}, prefix="model")
    rel = {"variant": "released"}
    cases = {
        "model.geometry.mode": {**rel, "geometry": {"mode": "off"}},
        "model.world_model.frame_offsets": {**rel, "world_model": {"frame_offsets": [-3, 0, 4]}},
        "model.encoder.backbone": {**rel, "encoder": {"backbone": "vitb14_reg4"}},
        "model.released.rope_dims": {**rel, "world_model": {"num_heads": 4}},
        "model.released.query_time_indices": {**rel, "released": {"query_time_indices": [4, 8]}},
        "model.released.key_time_indices": {**rel, "released": {"key_time_indices": [1, 4],
                                                                "query_time_indices": [4, 8]}},
    }
    for key, data in cases.items():
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            from_dict(ModelConfig, data, prefix="model")
    cfg = from_dict(ModelConfig, {"variant": "released", "released": {"attention_mask": "block_causal"},
                                  "ego": {"status_dim": 8}, "ema": {"momentum_start": 0.999, "schedule": "constant"}})
    assert cfg.released.attention_mask == "block_causal" and cfg.tokens_per_frame == 49 and cfg.current_index == 1
