"""Latent-WAM model: parameter counts at the paper config (meta device), causality of the world model, 3D-RoPE,
EMA, shapes, bf16 autocast, plan() vs forward(), attention maps, ablation switches, input errors.
Everything runs the tiny configs/demo.yaml model except the meta-device summary."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from latentwam.cli import main as cli
from latentwam.config import load_experiment
from latentwam.losses import compute_losses
from latentwam.model import LatentWAM, ModelInputError, ema_momentum
from latentwam.model.blocks import RoPE3D, apply_rope, block_causal_mask
from latentwam.model.config import EmaConfig, ModelConfig
from wamcore.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.yaml"
DEMO = ROOT / "configs" / "demo.yaml"


def make_batch(cfg: ModelConfig, b: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    """A batch shaped like CacheReader.get_batch (docs/design.md), as torch tensors."""
    g = torch.Generator().manual_seed(seed)
    t, m = cfg.num_frames, cfg.num_cameras
    h, w = cfg.encoder.crop_hw
    gh, gw = cfg.encoder.grid_hw
    ego = torch.randn(b, t, 8, generator=g)
    cmd = torch.randint(0, 4, (b, t), generator=g)
    ego[..., :4] = torch.nn.functional.one_hot(cmd, 4).float()
    cur = cfg.current_index
    return {
        "images": torch.randint(0, 256, (b, t, m, h, w, 3), generator=g, dtype=torch.uint8),
        "features": torch.randn(b, t, m, gh * gw, cfg.geometry.teacher_feature_dim, generator=g).half(),
        "ego_status": ego,
        "frame_mask": torch.ones(b, t, dtype=torch.bool),
        "ego_valid": torch.ones(b, t, dtype=torch.bool),
        "trajectory": torch.randn(b, 8, 3, generator=g),
        "trajectory_valid": torch.ones(b, dtype=torch.bool),
        "command": cmd[:, cur].clone(),
        "current_index": torch.full((b,), cur, dtype=torch.long),
    }


@pytest.fixture(scope="module")
def demo_cfg():
    return load_experiment(DEMO)


@pytest.fixture(scope="module")
def demo_model(demo_cfg):
    torch.manual_seed(0)
    return LatentWAM(demo_cfg.model).eval()


def with_model(cfg: ModelConfig, **sections) -> ModelConfig:
    """Copy of cfg with section fields replaced: with_model(cfg, world_model={"enabled": False})."""
    repl = {k: dataclasses.replace(getattr(cfg, k), **v) for k, v in sections.items()}
    return dataclasses.replace(cfg, **repl)


# ------------------------------------------------------------------------------------------------ sizes


def test_model_summary_matches_paper_counts():
    result = CliRunner().invoke(cli, ["model-summary", "--config", str(PAPER), "--json"])
    assert result.exit_code == 0, result.output
    s = json.loads(result.output)
    for key in ("encoder", "trajectory_decoder", "world_model", "plan_path", "trainable", "training_total"):
        assert isinstance(s[key], int) and s[key] > 0, key
    # Paper §4.1 / App. C: encoder 86.6M, 104M trainable, 191M with the EMA encoder.
    assert abs(s["encoder"] / 86.6e6 - 1) < 0.02
    assert abs(s["trainable"] / 104e6 - 1) < 0.05
    assert abs(s["training_total"] / 191e6 - 1) < 0.05
    # The EMA copy (SCWE + ego encoder) is all that is not trainable, besides DINOv2's unused mask_token.
    assert s["training_total"] - s["trainable"] == s["ema_target"] + 768
    assert s["plan_path"] == s["encoder"] + s["ego_encoder"] + s["trajectory_decoder"]
    # 4 decoder layers of width 256, FFN 1024 (+ queries, norms, heads).
    assert 4.2e6 < s["world_model"] < 4.4e6 and 4.2e6 < s["trajectory_decoder"] < 4.4e6
    text = CliRunner().invoke(cli, ["model-summary", "--config", str(PAPER)])
    assert text.exit_code == 0 and "trajectory_decoder" in text.output and "M" in text.output


def test_model_summary_reports_config_errors():
    result = CliRunner().invoke(
        cli, ["model-summary", "--config", str(PAPER), "--set", "model.world_model.enabled=false"]
    )
    assert result.exit_code == 2
    assert "model.ego.supervision" in result.output


# ---------------------------------------------------------------------------------------------- outputs


def test_forward_shapes_and_losses(demo_cfg, demo_model):
    cfg = demo_cfg.model
    b, t, m = 2, cfg.num_frames, cfg.num_cameras
    batch = make_batch(cfg, b)
    out = demo_model(batch)
    length = m * cfg.encoder.num_scene_queries + 1
    d = cfg.latent_dim
    assert out["trajectory"].shape == (b, 8, 3)
    assert out["trajectory_candidates"].shape == (b, 4, 8, 3)
    assert out["geometry_pred"].shape == (b, t, m, 512, cfg.geometry.teacher_feature_dim)
    assert out["world_pred"].shape == out["world_target"].shape == (b, t - 1, length, d)
    assert out["world_valid"].shape == (b, t - 1) and out["world_valid"].all()
    assert out["ego_command_logits"].shape == (b, t - 1, 4)
    assert out["ego_velocity"].shape == out["ego_acceleration"].shape == (b, t - 1, 2)
    assert not out["world_target"].requires_grad
    # the plan is the current command's candidate
    sel = out["trajectory_candidates"][torch.arange(b), batch["command"]]
    assert torch.equal(out["trajectory"], sel)
    losses = compute_losses(out, batch, demo_cfg.loss)
    assert set(losses) >= {"traj", "align", "wm", "ego", "total"}
    assert all(torch.isfinite(v) for v in losses.values())


@pytest.mark.slow
def test_world_model_is_causal(demo_cfg, demo_model):
    cfg = demo_cfg.model
    batch = make_batch(cfg, 2, seed=1)
    base = demo_model(batch)
    # Change frame 2 (offset +4): predictions of frames 1 and 2 (blocks 0, 1: context frames <= 1) and the plan
    # (current frame 1) must not move; the prediction of frame 3 (context includes frame 2) must.
    changed = dict(batch)
    changed["images"] = batch["images"].clone()
    changed["images"][:, 2] = 255 - changed["images"][:, 2]
    changed["ego_status"] = batch["ego_status"].clone()
    changed["ego_status"][:, 2, 4:] += 3.0
    out = demo_model(changed)
    torch.testing.assert_close(out["world_pred"][:, :2], base["world_pred"][:, :2], rtol=0, atol=1e-6)
    torch.testing.assert_close(out["trajectory"], base["trajectory"], rtol=0, atol=1e-6)
    assert (out["world_pred"][:, 2] - base["world_pred"][:, 2]).abs().max() > 1e-3
    # Changing the last frame touches no prediction at all (it is only ever a target).
    last = dict(batch)
    last["images"] = batch["images"].clone()
    last["images"][:, 3] = 0
    torch.testing.assert_close(demo_model(last)["world_pred"], base["world_pred"], rtol=0, atol=1e-6)
    # Changing frame 0 moves every prediction.
    first = dict(batch)
    first["images"] = batch["images"].clone()
    first["images"][:, 0] = 0
    diff = (demo_model(first)["world_pred"] - base["world_pred"]).abs().amax(dim=(0, 2, 3))
    assert (diff > 1e-4).all()


def test_invalid_context_frames_are_masked(demo_cfg, demo_model):
    cfg = demo_cfg.model
    batch = make_batch(cfg, 2, seed=2)
    batch["frame_mask"][0, 0] = False  # sample 0 has no frame at -1.5 s (start of its log)
    out = demo_model(batch)
    assert out["world_valid"].tolist() == [[False, True, True], [True, True, True]]
    assert torch.isfinite(out["world_pred"]).all()
    # With frame 0 masked, its pixels cannot influence the other predictions of that sample.
    changed = dict(batch)
    changed["images"] = batch["images"].clone()
    changed["images"][0, 0] = 0
    out2 = demo_model(changed)
    torch.testing.assert_close(out2["world_pred"][0, 1:], out["world_pred"][0, 1:], rtol=0, atol=1e-6)


def test_plan_equals_forward_trajectory(demo_cfg, demo_model):
    batch = make_batch(demo_cfg.model, 3, seed=3)
    full = demo_model(batch)
    planned = demo_model.plan({k: v for k, v in batch.items() if k != "features"})  # inference needs no teacher
    assert set(planned) == {"trajectory", "trajectory_candidates"}
    torch.testing.assert_close(planned["trajectory"], full["trajectory"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(planned["trajectory_candidates"], full["trajectory_candidates"], rtol=1e-5, atol=1e-5)


def test_pose_scale_multiplies_the_head_outputs_and_loads_old_checkpoints(demo_cfg, demo_model):
    """model.trajectory.pose_scale scales (x, y, heading) of every candidate; it is config, not a weight, so a
    state dict from before it existed (or from another scale) loads unchanged."""
    batch = make_batch(demo_cfg.model, 2, seed=5)
    scaled_cfg = with_model(demo_cfg.model, trajectory={"pose_scale": (2.0, 3.0, 0.5)})
    unit_cfg = with_model(demo_cfg.model, trajectory={"pose_scale": (1.0, 1.0, 1.0)})
    scaled, unit = LatentWAM(scaled_cfg).eval(), LatentWAM(unit_cfg).eval()
    assert not any("pose_scale" in k for k in demo_model.state_dict())
    scaled.load_state_dict(demo_model.state_dict())
    unit.load_state_dict(demo_model.state_dict())
    with torch.no_grad():
        a, b = scaled.plan(batch)["trajectory_candidates"], unit.plan(batch)["trajectory_candidates"]
    torch.testing.assert_close(a, b * torch.tensor([2.0, 3.0, 0.5]), rtol=1e-5, atol=1e-5)
    with pytest.raises(ConfigError, match="model.trajectory.pose_scale"):
        load_experiment(DEMO, ["model.trajectory.pose_scale=[1, 0, 1]"])


def test_attention_maps(demo_cfg, demo_model):
    cfg = demo_cfg.model
    batch = make_batch(cfg, 2, seed=4)
    plain = demo_model.plan(batch)
    with_maps = demo_model.plan(batch, attention_layers=2)
    torch.testing.assert_close(with_maps["trajectory"], plain["trajectory"], rtol=0, atol=0)
    att = with_maps["attention"]
    heads = demo_model.encoder.backbone.spec.num_heads
    assert att.shape == (2, cfg.num_cameras, 2, heads, cfg.encoder.num_scene_queries, 16, 32)
    # rows are softmax probabilities restricted to the patch columns (cls and queries take the rest)
    row = att.flatten(-2).sum(-1)
    assert (att >= 0).all() and (row <= 1 + 1e-5).all() and (row > 0).all()
    every = demo_model.attention_maps(batch, num_layers=1, all_frames=True)
    assert every.shape == (2, cfg.num_frames, cfg.num_cameras, 1, heads, cfg.encoder.num_scene_queries, 16, 32)
    torch.testing.assert_close(every[:, cfg.current_index, :, 0], att[:, :, 1], rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_bf16_autocast_forward_backward(demo_cfg):
    torch.manual_seed(0)
    model = LatentWAM(demo_cfg.model).train()
    batch = make_batch(demo_cfg.model, 2, seed=5)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(batch)
        losses = compute_losses(out, batch, demo_cfg.loss)
    assert out["world_pred"].dtype == torch.bfloat16
    assert losses["total"].dtype == torch.float32 and torch.isfinite(losses["total"])
    losses["total"].backward()
    grads = {n: p.grad for n, p in model.named_parameters() if p.requires_grad}
    for name in ("encoder.scene_queries", "encoder.backbone.blocks.0.attn.qkv.weight",
                 "encoder.backbone.patch_embed.proj.weight", "ego_encoder.proj.weight",
                 "world_model.future_queries", "trajectory_decoder.pose_queries",
                 "geometric_projector.0.weight", "ego_decoders.command.0.weight"):
        assert grads[name] is not None and torch.isfinite(grads[name]).all() and grads[name].abs().sum() > 0, name
    assert all(p.grad is None for p in model.target_encoder.parameters())
    assert not model.encoder.backbone.mask_token.requires_grad  # unused: would break DDP


# --------------------------------------------------------------------------------------------------- RoPE


def test_rope_depends_only_on_relative_positions():
    g = torch.Generator().manual_seed(0)
    rope = RoPE3D((10, 10, 12), (50.0, 10.0, 100.0))
    q = torch.randn(1, 1, 6, 32, generator=g, dtype=torch.float64)
    k = torch.randn(1, 1, 6, 32, generator=g, dtype=torch.float64)
    pq = torch.randint(0, 8, (6, 3), generator=g)
    pk = torch.randint(0, 8, (6, 3), generator=g)

    def scores(pq, pk):
        cq, sq = rope.cos_sin(pq)
        ck, sk = rope.cos_sin(pk)
        return (apply_rope(q, cq.double(), sq.double()) * apply_rope(k, ck.double(), sk.double())).sum(-1)

    base = scores(pq, pk)
    for axis in range(3):
        shift = torch.zeros(3, dtype=torch.long)
        shift[axis] = 5
        torch.testing.assert_close(scores(pq + shift, pk + shift), base, rtol=0, atol=1e-5)  # fp32 angles
        # a shift of one side only changes the scores: every axis is encoded
        assert (scores(pq + shift, pk) - base).abs().max() > 1e-3
    # identity at position 0 and norm preservation
    c0, s0 = rope.cos_sin(torch.zeros(6, 3, dtype=torch.long))
    torch.testing.assert_close(apply_rope(q, c0.double(), s0.double()), q)
    c, s = rope.cos_sin(pq)
    torch.testing.assert_close(apply_rope(q, c.double(), s.double()).norm(dim=-1), q.norm(dim=-1))


def test_rope_split_and_bases_at_paper_config():
    cfg = ModelConfig()
    assert cfg.rope_dims() == (10, 10, 12)  # head dim 256 / 8 = 32, three even parts
    rope = RoPE3D(cfg.rope_dims(), cfg.world_model.rope_bases)
    torch.testing.assert_close(rope.inv_freq_0, 50.0 ** (-torch.arange(0, 10, 2) / 10.0))
    torch.testing.assert_close(rope.inv_freq_1, 10.0 ** (-torch.arange(0, 10, 2) / 10.0))
    torch.testing.assert_close(rope.inv_freq_2, 100.0 ** (-torch.arange(0, 12, 2) / 12.0))


def test_block_causal_mask_and_world_model_positions(demo_model):
    blocks = torch.tensor([0, 0, 1, 1, 2])
    mask = block_causal_mask(blocks, blocks)
    assert mask.tolist() == [
        [True, True, False, False, False],
        [True, True, False, False, False],
        [True, True, True, True, False],
        [True, True, True, True, False],
        [True, True, True, True, True],
    ]
    wm = demo_model.world_model
    length = wm.tokens_per_frame
    # query block i sees key frames <= i, and the ego token (last of each frame) sits at camera index M
    assert wm.causal_mask.shape == (3 * length, 3 * length)
    assert wm.causal_mask[0, :length].all() and not wm.causal_mask[0, length:].any()
    assert wm.causal_mask[-1].all()


# ---------------------------------------------------------------------------------------------------- EMA


def test_ema_update_math(demo_cfg):
    torch.manual_seed(0)
    model = LatentWAM(demo_cfg.model)
    online = dict(model.encoder.named_parameters())
    target = dict(model.target_encoder.named_parameters())
    assert all(torch.equal(online[n], target[n]) for n in online)  # starts as a copy
    with torch.no_grad():
        for p in model.encoder.parameters():
            p.add_(1.0)
        model.ego_encoder.proj.weight.mul_(3.0)
    before = {n: p.clone() for n, p in target.items()}
    before_ego = model.target_ego_encoder.proj.weight.clone()
    model.update_ema(0.9)
    for n in online:
        torch.testing.assert_close(target[n], 0.9 * before[n] + 0.1 * online[n])
    torch.testing.assert_close(model.target_ego_encoder.proj.weight,
                               0.9 * before_ego + 0.1 * model.ego_encoder.proj.weight)
    snap = {n: p.clone() for n, p in target.items()}
    model.update_ema(1.0)
    assert all(torch.equal(target[n], snap[n]) for n in target)
    model.update_ema(0.0)
    assert all(torch.equal(target[n], online[n]) for n in target)
    with pytest.raises(ValueError):
        model.update_ema(1.5)


def test_ema_momentum_schedule():
    cos = EmaConfig()
    assert ema_momentum(0, 1000, cos) == pytest.approx(0.996)
    assert ema_momentum(1000, 1000, cos) == pytest.approx(1.0)
    assert ema_momentum(500, 1000, cos) == pytest.approx(0.998)
    values = [ema_momentum(s, 100, cos) for s in range(101)]
    assert all(a <= b for a, b in zip(values, values[1:]))
    lin = EmaConfig(schedule="linear")
    assert ema_momentum(250, 1000, lin) == pytest.approx(0.997)
    assert ema_momentum(10, 100, EmaConfig(schedule="constant")) == pytest.approx(0.996)


# ---------------------------------------------------------------------------------------------- ablations


@pytest.mark.slow
@pytest.mark.parametrize(
    "sections",
    [
        {},
        {"encoder": {"use_scene_queries": False}, "world_model": {"enabled": False}, "ego": {"supervision": False}},
        {"geometry": {"mode": "concat"}},
        {"geometry": {"mode": "off"}, "ego": {"supervision": False}},
        {"world_model": {"frame_offsets": (0, 8)}},
        {"world_model": {"frame_offsets": (-3, -2, -1, 0, 2, 4, 6, 8)}},
        {"encoder": {"lora_rank": 4}},
        {"encoder": {"shared_projection": False}},
        {"encoder": {"shared_projection": False}, "geometry": {"mode": "off"}},
    ],
    ids=["full", "no-scene-queries", "geometry-concat", "geometry-off-no-ego", "offsets-0-8", "offsets-stride-2",
         "lora", "two-projections", "two-projections-geometry-off"],
)
def test_ablation_switches_run(demo_cfg, sections):
    cfg = with_model(demo_cfg.model, **sections)
    torch.manual_seed(0)
    model = LatentWAM(cfg)
    batch = make_batch(cfg, 1, seed=6)
    out = model(batch)
    losses = compute_losses(out, batch, demo_cfg.loss)
    losses["total"].backward()
    # every trainable parameter gets a gradient: DistributedDataParallel needs no find_unused_parameters
    unused = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not unused, unused
    geo = cfg.geometry.mode
    assert ("align" in losses) == (geo == "distill")
    assert ("wm" in losses) == cfg.world_model.enabled
    assert ("ego" in losses) == cfg.ego.supervision
    if cfg.world_model.enabled:
        assert out["world_pred"].shape[1] == cfg.num_frames - 1
    else:
        assert model.target_encoder is None
        assert out["geometry_pred"].shape[1] == 1  # only the current frame is encoded (and aligned)
    if cfg.encoder.lora_rank:
        trainable = {n for n, p in model.encoder.backbone.named_parameters() if p.requires_grad}
        assert trainable and all("lora_" in n for n in trainable)
        assert model.encoder.scene_queries.requires_grad
    torch.testing.assert_close(model.plan(batch)["trajectory"], out["trajectory"], rtol=1e-5, atol=1e-5)


def test_lora_starts_as_the_base_model(demo_cfg):
    base = LatentWAM(demo_cfg.model)
    lora = LatentWAM(with_model(demo_cfg.model, encoder={"lora_rank": 4}))
    src = base.state_dict()
    with torch.no_grad():  # same weights under the wrapped names (blocks.i.attn.qkv.base.weight)
        for name, tensor in lora.state_dict().items():
            if "lora_" not in name:
                tensor.copy_(src[name.replace(".base.", ".")])
    batch = make_batch(demo_cfg.model, 1, seed=7)
    torch.testing.assert_close(lora.plan(batch)["trajectory"], base.plan(batch)["trajectory"], rtol=1e-5, atol=1e-6)


def test_pretrained_backbone_weights_are_loaded(demo_cfg, tmp_path):
    """A DINOv2 checkpoint in the original facebookresearch format (random, tiny) goes through the real loader."""
    from wamcore.nn.dinov2 import build_dinov2

    enc = demo_cfg.model.encoder
    torch.manual_seed(123)
    ref = build_dinov2(enc.backbone, **enc.backbone_overrides())
    path = tmp_path / "dinov2_tiny_pretrain.pth"
    torch.save(ref.state_dict(), path)
    cfg = with_model(demo_cfg.model, encoder={"pretrained_weights": str(path)})
    model = LatentWAM(cfg)
    for name, p in ref.state_dict().items():
        assert torch.equal(model.encoder.backbone.state_dict()[name], p), name
        assert torch.equal(model.target_encoder.backbone.state_dict()[name], p), name


# ------------------------------------------------------------------------------------------------- errors


def test_config_cross_checks_name_the_field(demo_cfg):
    with pytest.raises(ConfigError, match="model.world_model.enabled"):
        with_model(demo_cfg.model, encoder={"use_scene_queries": False})
    with pytest.raises(ConfigError, match="frame_offsets"):
        with_model(demo_cfg.model, world_model={"frame_offsets": (-3, 4, 8)})
    with pytest.raises(ConfigError, match="rope_dims"):
        with_model(demo_cfg.model, world_model={"rope_dims": (10, 10, 10)})
    with pytest.raises(ConfigError, match="model.encoder.crop_hw"):
        load_experiment(DEMO, ["model.encoder.crop_hw=[224, 450]"])


def test_batch_mismatches_are_clear_errors(demo_cfg, demo_model):
    cfg = demo_cfg.model
    batch = make_batch(cfg, 1)
    bad = dict(batch, features=torch.zeros(1, 4, 3, 512, 32, dtype=torch.float16))
    with pytest.raises(ModelInputError, match="teacher_feature_dim"):
        demo_model(bad)
    bad = dict(batch, images=batch["images"][:, :2], ego_status=batch["ego_status"][:, :2])
    with pytest.raises(ModelInputError, match="frame_offsets"):
        demo_model(bad)
    bad = dict(batch, current_index=torch.zeros(1, dtype=torch.long))
    with pytest.raises(ModelInputError, match="current_index"):  # the values: checked on the CPU batch
        demo_model.check_batch(bad, training=False)
    demo_model.check_batch(batch, training=False)
    bad = dict(batch, images=batch["images"].float())
    with pytest.raises(ModelInputError, match="uint8"):
        demo_model.plan(bad)
