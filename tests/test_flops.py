"""FLOPs counted from the code (latentwam.model.flops) against analytic counts of the architecture, the
``model-summary --flops`` CLI, and the GPU peak table of wamcore.device.

Analytic convention (the counter's): 2 FLOPs per multiply-add of every matrix product (linear layers, the patch
convolution, the attention products Q K^T and A V), nothing for elementwise ops; backward = 2x forward for a
product whose input needs a gradient (input and weight gradients), 1x where only the weight gets one (the patch
convolution on pixels)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from latentwam.cli import main as cli
from latentwam.config import load_experiment
from latentwam.model.config import ModelConfig
from latentwam.model.flops import count_planning, count_training, training_flops_per_sample
from wamcore.device import mfu, peak_bf16_flops
from wamcore.nn.dinov2 import DINOV2_SPECS

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "configs" / "demo.yaml"
PAPER = ROOT / "configs" / "paper.yaml"


def linear(tokens: int, d_in: int, d_out: int) -> int:
    return 2 * tokens * d_in * d_out


def mlp(tokens: int, dims: list[int]) -> int:
    return sum(linear(tokens, a, b) for a, b in zip(dims, dims[1:]))


def vit_image_forward(cfg: ModelConfig, *, with_patches: bool) -> tuple[int, int]:
    """(forward FLOPs of the SCWE on one camera image, of which the patch convolution), from the config."""
    enc = cfg.encoder
    spec = DINOV2_SPECS[enc.backbone]
    d = enc.embed_dim or spec.embed_dim
    depth = enc.depth or spec.depth
    hidden = int(d * (enc.mlp_ratio or spec.mlp_ratio))
    gh, gw = enc.grid_hw
    s, q = gh * gw, enc.num_scene_queries
    n = 1 + spec.num_register_tokens + s + q  # tokens through every block: cls, registers, patches, queries
    conv = linear(s, 3 * spec.patch_size**2, d)
    block = linear(n, d, 3 * d) + linear(n, d, d) + linear(n, d, hidden) + linear(n, hidden, d)
    attention = 2 * 2 * n * n * d  # Q K^T and A V over all heads
    projected = (s if with_patches else 0) + q  # the shared D_e -> D_l MLP on patches (L_align) and queries
    projection = mlp(projected, [d, enc.projection_hidden_dim, cfg.latent_dim])
    return conv + depth * (block + attention) + projection, conv


def encoder_training(cfg: ModelConfig) -> tuple[int, int]:
    """(online SCWE, EMA target SCWE) FLOPs per training sample: all T frames trained, T-1 target frames."""
    images = cfg.num_frames * cfg.num_cameras
    fwd, conv = vit_image_forward(cfg, with_patches=True)
    target, _ = vit_image_forward(cfg, with_patches=False)
    return images * (3 * fwd - conv), (cfg.num_frames - 1) * cfg.num_cameras * target


def decoder_forward(lq: int, lk: int, d: int, ffn: int, layers: int) -> int:
    self_attn = linear(lq, d, 3 * d) + linear(lq, d, d) + 2 * 2 * lq * lq * d
    cross = linear(lq, d, d) + linear(lk, d, 2 * d) + linear(lq, d, d) + 2 * 2 * lq * lk * d
    return layers * (self_attn + cross + mlp(lq, [d, ffn, d]))


def paper_analytic(cfg: ModelConfig) -> dict[str, int]:
    """Training FLOPs per sample of the dominant parts, and the planning FLOPs of the paper model."""
    online, target = encoder_training(cfg)
    geo, gh, gw = cfg.geometry, *cfg.encoder.grid_hw
    patches = cfg.num_frames * cfg.num_cameras * gh * gw
    dims = [cfg.latent_dim] + [geo.projector_hidden_dim] * (geo.projector_depth - 1) + [geo.teacher_feature_dim]
    d, length = cfg.latent_dim, cfg.tokens_per_frame
    wm, tr = cfg.world_model, cfg.trajectory
    lq = (cfg.num_frames - 1) * length
    world = decoder_forward(lq, lq, d, wm.ffn_dim, wm.num_layers) + linear(lq, d, d)
    poses = tr.num_candidates * tr.num_poses
    traj = decoder_forward(poses, length, d, tr.ffn_dim, tr.num_layers) + mlp(poses, [d, tr.head_hidden_dim, 3])
    plan_image, _ = vit_image_forward(cfg, with_patches=False)
    return {"encoder": online, "target_encoder": target, "geometric_projector": 3 * mlp(patches, dims),
            "world_model": 3 * world, "trajectory_decoder": 3 * traj,
            "planning": cfg.num_cameras * plan_image + traj}


@pytest.fixture(scope="module")
def demo():
    return load_experiment(DEMO)


@pytest.fixture(scope="module")
def demo_counts(demo):
    """{batch: ((training total, by module), (planning total, by module))} per sample at batches 1 and 3."""
    return {b: (count_training(demo.model, demo.loss, batch=b), count_planning(demo.model, batch=b)) for b in (1, 3)}


@pytest.mark.slow
def test_encoder_flops_of_the_tiny_model_equal_the_analytic_vit_count(demo, demo_counts):
    """Attention is half the tiny ViT's FLOPs (517 tokens at width 64), so a counter that missed
    scaled_dot_product_attention on the meta device would be ~50% off, not within 1%."""
    (train_total, parts), (plan_total, plan_parts) = demo_counts[3]
    online, target = encoder_training(demo.model)
    assert parts["encoder"] == pytest.approx(online, rel=0.01)
    assert parts["target_encoder"] == pytest.approx(target, rel=0.01)
    image, _ = vit_image_forward(demo.model, with_patches=False)
    assert plan_parts["encoder"] == pytest.approx(demo.model.num_cameras * image, rel=0.01)
    assert plan_total < train_total


@pytest.mark.slow
def test_flops_per_sample_do_not_depend_on_the_batch(demo, demo_counts):
    for kind in (0, 1):  # training, planning
        (one_total, one), (three_total, three) = demo_counts[1][kind], demo_counts[3][kind]
        assert three_total == pytest.approx(one_total, rel=1e-9)
        assert three == pytest.approx(one, rel=1e-9)
    assert training_flops_per_sample(demo.model, demo.loss) == pytest.approx(demo_counts[1][0][0], rel=1e-9)


@pytest.fixture(scope="module")
def paper_cli():
    """``model-summary --flops --json`` of the paper config, run as the user runs it."""
    r = subprocess.run([sys.executable, "-m", "latentwam.cli", "model-summary", "--config", str(PAPER), "--flops",
                        "--json"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout)


@pytest.mark.slow
def test_paper_training_flops_lie_in_the_analytic_range(paper_cli):
    """Range: the analytic count of the two SCWEs, phi and both decoders (4.867 TFLOP) up to 1% more for the
    parts it leaves out (ego encoder and decoders, heads: < 0.01%)."""
    cfg = load_experiment(PAPER).model
    expected = paper_analytic(cfg)
    flops = paper_cli["flops"]
    lower = sum(v for k, v in expected.items() if k != "planning")
    assert lower <= flops["training_per_sample"] <= 1.01 * lower
    assert 4.8e12 < lower < 4.9e12
    for name in ("encoder", "target_encoder", "geometric_projector", "world_model", "trajectory_decoder"):
        assert flops["training_by_module"][name] == pytest.approx(expected[name], rel=0.01), name
    assert flops["planning_per_sample"] == pytest.approx(expected["planning"], rel=0.01)
    assert flops["planning_per_sample"] < flops["training_per_sample"] / 10


@pytest.mark.slow
def test_model_summary_cli_reports_flops_by_module_that_sum_to_the_total(paper_cli):
    assert paper_cli["encoder"] > 80_000_000  # the parameter counts are still there
    flops = paper_cli["flops"]
    for kind in ("training", "planning"):
        parts = flops[f"{kind}_by_module"]
        assert parts and all(v > 0 for v in parts.values()), parts
        assert sum(parts.values()) == pytest.approx(flops[f"{kind}_per_sample"], rel=1e-9)
    assert set(flops["planning_by_module"]) == {"encoder", "ego_encoder", "trajectory_decoder"}
    shares = {k: v / flops["training_per_sample"] for k, v in flops["training_by_module"].items()}
    assert 0.70 < shares["encoder"] < 0.80 and 0.15 < shares["target_encoder"] < 0.22


@pytest.mark.slow
def test_model_summary_prints_the_flop_table_after_the_parameters():
    r = CliRunner().invoke(cli, ["model-summary", "--config", str(DEMO), "--flops"])
    assert r.exit_code == 0, r.output
    params, flops = r.output.split("FLOPs per sample")
    assert "training_total" in params
    rows = {line.split()[0]: line for line in flops.splitlines()[2:]}
    assert {"encoder", "target_encoder", "geometric_projector", "world_model", "total"} <= set(rows)
    assert "GFLOP" in rows["total"] and rows["total"].count("100.0%") == 2


@pytest.mark.parametrize("name, peak", [
    ("NVIDIA H100 80GB HBM3", 989e12),
    ("NVIDIA H100 PCIe", 756e12),
    ("NVIDIA H100 NVL", 835e12),
    ("NVIDIA H200", 989e12),
    ("NVIDIA A100-SXM4-80GB", 312e12),
    ("NVIDIA A100 80GB PCIe", 312e12),
    ("NVIDIA B200", 2250e12),
    ("NVIDIA L40S", 362e12),
    ("NVIDIA A10", 125e12),
    ("NVIDIA A10G", None),  # not an A10
    ("NVIDIA GeForce RTX 4090", None),
    ("cpu", None),
])
def test_peak_bf16_flops_by_the_name_torch_reports(name, peak):
    assert peak_bf16_flops(name) == peak


def test_mfu_is_the_achieved_rate_over_the_peak():
    assert mfu(4.867e12, 100.0, 989e12) == pytest.approx(4.867e14 / 989e12)
    with pytest.raises(ValueError, match="peak > 0"):
        mfu(4.867e12, 100.0, 0.0)
