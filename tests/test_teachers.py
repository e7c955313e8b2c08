"""Teachers: the built-in tiny teacher, the WorldMirror / VGGT geometry transformer, priors and weight loading."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.torch import save_file

from pipeline.teachers.base import TeacherError, available_teachers, build_teacher, sha256_file
from pipeline.teachers.geometry_transformer import GeometryTransformerConfig, VisualGeometryTransformer
from pipeline.teachers.priors import intrinsics_prior, normalize_depth, pose_prior, rotation_to_quaternion_xyzw
from wamcore.nn.rope import Rope2D, grid_positions

REPO = Path(__file__).resolve().parents[1]
H, W = 224, 448


def _frame_inputs(b: int = 1, m: int = 3, seed: int = 0):
    """Real-looking inputs for B frames of M views: random pixels, K' of the 224x448 crop, a 3-camera rig."""
    rng = np.random.default_rng(seed)
    images = torch.from_numpy(rng.integers(0, 256, (b, m, H, W, 3), dtype=np.uint8))
    k = torch.tensor([[300.0, 0.0, 224.0], [0.0, 300.0, 112.0], [0.0, 0.0, 1.0]])
    intrinsics = k.expand(b, m, 3, 3).clone()
    cam2world = torch.eye(4).expand(b, m, 4, 4).clone()
    for v in range(m):  # cameras spread along x and yawed, relative to view 0
        yaw = 0.6 * (v - (m - 1) / 2) if v else 0.0
        c, s = np.cos(yaw), np.sin(yaw)
        cam2world[:, v, :3, :3] = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float32)
        cam2world[:, v, 0, 3] = 0.5 * v
    return images, intrinsics, cam2world


# ----------------------------------------------------------------------------------------------- tiny teacher
def test_tiny_teacher_registered_with_default_real_shapes():
    assert {"tiny", "worldmirror", "vggt"} <= set(available_teachers())
    teacher = build_teacher("tiny")
    out = teacher(*_frame_inputs(b=2))
    assert out.shape == (2, 3, 512, 2048) and out.dtype == torch.float32  # (B, M, S, D)
    assert torch.isfinite(out).all()
    info = teacher.info
    assert info.feature_dim == 2048 and info.patch_size == 14 and info.patch_start_idx == 7
    assert info.license_name == "Apache-2.0 (built-in, random weights)"
    assert json.loads(json.dumps(info.to_dict()))["config"]["seed"] == 0


def test_tiny_teacher_uses_priors_view_order_and_pixels():
    teacher = build_teacher("tiny", feature_dim=64)
    images, k, c2w = _frame_inputs()
    base = teacher(images, k, c2w)
    moved = c2w.clone()
    moved[:, 2, 2, 3] += 3.0  # a different rig geometry -> a different pose prior
    assert (teacher(images, k, moved) - base).abs().max() > 1e-4
    k2 = k.clone()
    k2[..., 0, 0] = 150.0
    assert (teacher(images, k2, c2w) - base).abs().max() > 1e-4
    # View 0 gets its own camera/register tokens: swapping views is not a mere permutation of the output.
    perm = [1, 0, 2]
    swapped = teacher(images[:, perm], k[:, perm], c2w[:, perm])
    assert (swapped[:, perm] - base).abs().max() > 1e-4
    # Each patch token sees its own pixels: changing one 14x14 patch changes that view's features most there.
    poked = images.clone()
    poked[0, 1, :14, :14] = 255 - poked[0, 1, :14, :14]
    diff = (teacher(poked, k, c2w) - base).abs().amax(dim=-1)[0]  # (M, S)
    assert int(diff[1].argmax()) == 0


@pytest.mark.slow
@pytest.mark.parametrize("max_frames_per_call", [None, 2])
def test_teacher_writes_into_out_the_cast_of_its_output(max_frames_per_call):
    """``out=`` (the build's shard buffer) receives exactly the float32 output rounded to out's dtype, as
    numpy's astype would; with a projection it is computed a block of rows at a time, chunked over frames."""
    teacher = build_teacher("tiny", feature_dim=2048, max_frames_per_call=max_frames_per_call)
    inputs = _frame_inputs(b=3, seed=1)
    ref = teacher(*inputs).numpy()  # (3, M, S, D) float32
    out = torch.full(ref.shape, float("nan"), dtype=torch.float16)
    assert teacher(*inputs, out=out) is out
    assert np.array_equal(out.numpy().view(np.uint16), ref.astype(np.float16).view(np.uint16))
    out32 = torch.empty(ref.shape)
    assert torch.equal(teacher(*inputs, out=out32), torch.from_numpy(ref))
    with pytest.raises(TeacherError, match="out must be"):
        teacher(*inputs, out=torch.empty(2, *ref.shape[1:]))


@pytest.mark.slow
def test_tiny_teacher_is_bit_identical_across_processes_and_rejects_weights():
    script = textwrap.dedent(
        """
        import sys, numpy as np, torch
        torch.set_num_threads(1)
        sys.path.insert(0, sys.argv[1])
        from tests.test_teachers import _frame_inputs
        from pipeline.teachers.base import build_teacher
        t = build_teacher("tiny", seed=int(sys.argv[2]), feature_dim=96)
        out = t(*_frame_inputs(b=2, seed=3))
        sd = t.model.state_dict()
        w = torch.cat([sd[k].flatten() for k in sorted(sd)])
        sys.stdout.write(out.numpy().tobytes().hex()[:4000] + " " + str(out.double().sum().item()) """
        """+ " " + w.numpy().tobytes().hex()[-4000:])
        """
    )

    def run(seed: int) -> str:
        res = subprocess.run(
            [sys.executable, "-c", script, str(REPO), str(seed)], capture_output=True, text=True, check=True,
            env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"},
        )
        return res.stdout

    a, b, c = run(0), run(0), run(1)
    assert a == b
    assert a != c
    with pytest.raises(TeacherError, match="built-in random weights"):
        build_teacher("tiny", weights="/nonexistent/model.safetensors")


def test_teacher_input_errors_name_the_problem():
    teacher = build_teacher("tiny", feature_dim=32)
    images, k, c2w = _frame_inputs()
    with pytest.raises(TeacherError, match="uint8"):
        teacher(images.float(), k, c2w)
    with pytest.raises(TeacherError, match="multiple of the patch size"):
        teacher(images[:, :, :220], k, c2w)
    bad = c2w.clone()
    bad[0, 1, 0, 3] = float("nan")
    with pytest.raises(TeacherError, match=r"non-finite cam2world in frame\(s\) \[0\]"):
        teacher(images, k, bad)
    with pytest.raises(TeacherError, match="intrinsics must be"):
        teacher(images, k[:, :2], c2w)


# ------------------------------------------------------------------------------------------------- priors
def test_pose_prior_worked_example():
    c2w = torch.eye(4).expand(1, 2, 4, 4).clone()
    c2w[0, 1, 2, 3] = 1.5  # second camera 1.5 m ahead (OpenCV z forward)
    got = pose_prior(c2w)  # (1, 2, 7): normalised translation + xyzw quaternion
    want = torch.tensor([[[0.5, 0.5, 0.1, 0, 0, 0, 1], [0.5, 0.5, 0.9, 0, 0, 0, 1]]])
    assert torch.allclose(got, want, atol=1e-6)
    # The rig's scale and offset are discarded, per batch element; more than 10 views use the 5/95 % quantiles.
    other = c2w.clone()
    other[0, :, :3, 3] += torch.tensor([4.0, -2.0, 7.0])
    other[0, 1, 2, 3] += 148.5  # the same rig 100x larger, elsewhere
    assert torch.allclose(pose_prior(torch.cat([c2w, other], 0)), want.expand(2, 2, 7), atol=1e-6)
    many = torch.eye(4).expand(1, 12, 4, 4).clone()
    many[0, :, 0, 3] = torch.arange(12.0)
    many[0, 11, 0, 3] = 1000.0  # an outlier beyond the 95 % quantile is clamped to the cube
    t = pose_prior(many)[0, :, 0]
    assert t.min() >= 0 and t.max() == 1.0 and t[10] < 1.0


def test_intrinsics_prior_worked_example():
    k = torch.tensor([[300.0, 0, 224], [0, 300.0, 112], [0, 0, 1]]).expand(1, 1, 3, 3)
    got = intrinsics_prior(k, height=224, width=448)[0, 0]
    assert torch.allclose(got, torch.tensor([0.6696, 1.3393, 0.5, 0.5]), atol=1e-4)


def _rotation(axis: torch.Tensor, angle: float) -> torch.Tensor:
    a = axis / axis.norm()
    kx = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda v: sum(x * x for x in v) > 1e-2),
    st.floats(-np.pi, np.pi),
)
def test_quaternion_is_xyzw_scalar_last_and_round_trips(axis, angle):
    axis_t = torch.tensor(axis, dtype=torch.float64)
    rot = _rotation(axis_t, angle)
    q = rotation_to_quaternion_xyzw(rot)  # (4,) x, y, z, w
    assert q[3] >= 0 and abs(q.norm().item() - 1) < 1e-9
    expect = torch.cat([axis_t / axis_t.norm() * np.sin(angle / 2),
                        torch.tensor([np.cos(angle / 2)], dtype=torch.float64)])
    expect = -expect if expect[3] < 0 else expect
    assert torch.allclose(q, expect, atol=1e-7) or (abs(expect[3]) < 1e-7 and torch.allclose(q, -expect, atol=1e-7))


# ------------------------------------------------------------------------------------------------- RoPE
def test_rope_convention_rows_then_columns_rotate_half():
    head_dim = 8
    pos = torch.tensor([[3, 5]])  # (row, col)
    q = torch.randn(1, 1, 1, head_dim)
    got = Rope2D(100.0).tables(pos, head_dim)(q)[0, 0, 0]
    # Explicit: half 0 (dims 0-3) by the row, half 1 (dims 4-7) by the column; pairs (i, i + 2) in a half,
    # frequencies 100 ** (-(0, 2) / 4).
    want = torch.empty(head_dim)
    for half, p in ((0, 3.0), (1, 5.0)):
        for j in range(2):
            theta = p * 100.0 ** (-(2 * j) / 4)
            a, b = q[0, 0, 0, 4 * half + j], q[0, 0, 0, 4 * half + j + 2]
            want[4 * half + j] = a * np.cos(theta) - b * np.sin(theta)
            want[4 * half + j + 2] = b * np.cos(theta) + a * np.sin(theta)
    assert torch.allclose(got, want, atol=1e-6)
    # Relative: q.k after RoPE depends only on the position difference.
    rope = Rope2D(100.0)
    k = torch.randn(1, 1, 1, head_dim)
    def score(pq, pk):
        tq, tk = rope.tables(torch.tensor([pq]), head_dim), rope.tables(torch.tensor([pk]), head_dim)
        return (tq(q) * tk(k)).sum().item()
    assert abs(score((2, 7), (4, 1)) - score((12, 9), (14, 3))) < 1e-4
    # Layout: special tokens at (0, 0), patches row-major at (y + 1, x + 1).
    g = grid_positions(2, 3, num_special=7)
    assert g[:7].abs().sum() == 0 and g[7].tolist() == [1, 1] and g[7 + 4].tolist() == [2, 2]


# ------------------------------------------------------------------------------------- WorldMirror / VGGT
REDUCED = dict(embed_dim=64, depth=2, num_heads=4, dino_depth=1, dino_num_heads=4)
WM_CONFIG_JSON = {  # the released config.json's keys (huggingface_hub mixin) + this project's size fields
    "img_size": 518, "patch_size": 14, "embed_dim": 64, "gs_dim": 256, "enable_cond": True, "enable_cam": True,
    "enable_pts": True, "enable_depth": True, "enable_norm": True, "enable_gs": True,
    "patch_embed": "dinov2_vitl14_reg", "fixed_patch_embed": False, "sampling_strategy": "uniform",
    "dpt_gradient_checkpoint": False, "condition_strategy": ["token", "pow3r", "token"],
    "depth": 2, "num_heads": 4, "dino_depth": 1, "dino_num_heads": 4,
}


def _random_model(enable_cond: bool, seed: int = 0) -> VisualGeometryTransformer:
    torch.manual_seed(seed)
    model = VisualGeometryTransformer(GeometryTransformerConfig(enable_cond=enable_cond, **REDUCED))
    with torch.no_grad():  # non-trivial tokens / LayerScale so every tensor influences the output
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model.eval()


def _save_checkpoint(folder: Path, tensors: dict, config: dict) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(folder / "model.safetensors"))
    (folder / "config.json").write_text(json.dumps(config))
    return folder


def _wm_tensors(model: VisualGeometryTransformer) -> dict:
    sd = {f"visual_geometry_transformer.{k}": v for k, v in model.state_dict().items()}
    sd["cam_head.trunk.0.attn.qkv.weight"] = torch.randn(6, 4)  # heads: present in the file, skipped knowingly
    sd["gs_head.scratch.output_conv.weight"] = torch.randn(2, 3)
    sd["gs_renderer.sh_mask"] = torch.ones(3)
    return sd


@pytest.mark.slow
def test_worldmirror_loads_through_the_real_path_and_matches(tmp_path):
    model = _random_model(enable_cond=True)
    folder = _save_checkpoint(tmp_path / "HunyuanWorld-Mirror", _wm_tensors(model), WM_CONFIG_JSON)
    teacher = build_teacher("worldmirror", weights=folder)
    images, k, c2w = _frame_inputs(b=2)
    got = teacher(images, k, c2w)
    assert got.shape == (2, 3, 512, 128)  # (B, M, S, 2 * width)
    x = images.permute(0, 1, 4, 2, 3).float() / 255.0
    with torch.no_grad():
        ref = model.patch_features(x, pose=pose_prior(c2w), rays=intrinsics_prior(k, H, W), cond_flags=(1, 0, 1))
    assert torch.equal(got, ref)
    info = teacher.info
    assert info.patch_start_idx == 7 and info.feature_dim == 128 and info.config["cond_flags"] == [1, 0, 1]
    assert info.config["head_tensors_skipped"] == 3 and info.license_name.startswith("Tencent HunyuanWorld-Mirror")
    assert info.weights_sha256 == sha256_file(folder / "model.safetensors")
    # The priors reach the tokens: flags [0, 0, 0] give other features; the file alone works too.
    no_prior = build_teacher("worldmirror", weights=folder / "model.safetensors", cond_flags=(0, 0, 0),
                             compute_sha256=False)
    assert (no_prior(images, k, c2w) - got).abs().max() > 1e-4
    # Global attention mixes the views: another view's pixels change view 0's features.
    other = images.clone()
    other[:, 2] = 255 - other[:, 2]
    assert (teacher(other, k, c2w)[:, 0] - got[:, 0]).abs().max() > 1e-4


def _assert_same_mlp_embedding(got: torch.Tensor, embed: torch.nn.Sequential, x: torch.Tensor) -> None:
    """``got`` equals ``embed(x)`` (Linear -> SiLU -> Linear) up to fp32 summation order.

    A K-term fp32 dot product summed in any order is within gamma_K = K u / (1 - K u) (u = 2^-24) of the exact
    value, relative to the sum of the terms' magnitudes; SiLU is 1.1-Lipschitz and |silu(z)| <= |z|. Two results
    computed in different orders differ by at most twice each one's bound, propagated through the second layer.
    """
    lin1, lin2 = embed[0], embed[2]
    gamma = lambda k: k * 2.0**-24 / (1 - k * 2.0**-24)
    w1, b1, w2, b2 = (t.detach().double() for t in (lin1.weight, lin1.bias, lin2.weight, lin2.bias))
    mag1 = w1.abs() @ x.double().abs() + b1.abs()  # (C,) magnitude of the first layer's terms
    mag2 = w2.abs() @ (1.1 * mag1) + b2.abs()  # (C,) magnitude of the second layer's terms
    bound = 2 * (gamma(lin1.in_features + 1) * 1.1 * (w2.abs() @ mag1) + gamma(lin2.in_features + 1) * mag2)
    want = embed(x.float()).double()
    diff = (got.double() - want).abs()
    assert bool((diff <= bound).all()), f"max |diff| {diff.max():.3g} over the bound {bound.max():.3g}"
    assert bool((diff <= 1e-3 * mag2).all())  # and the bound itself is tight enough to catch a wrong token


def test_worldmirror_token_layout():
    model = _random_model(enable_cond=True)
    images, k, c2w = _frame_inputs(b=1)
    x = images.permute(0, 1, 4, 2, 3).float() / 255.0
    pose, rays = pose_prior(c2w), intrinsics_prior(k, H, W)
    with torch.no_grad():
        tok = model.build_tokens(x, pose=pose, rays=rays, cond_flags=(1, 0, 1))  # (B*S, 519, C)
        assert tok.shape == (3, 7 + 512, 64)
        assert torch.equal(tok[0, 0], model.cam_token[0, 0, 0]) and torch.equal(tok[1, 0], model.cam_token[0, 1, 0])
        assert torch.equal(tok[2, 1:5], model.reg_token[0, 1]) and torch.equal(tok[0, 1:5], model.reg_token[0, 0])
        # The layout puts exactly these embeddings at 5 and 6; batched vs single-row matmuls may sum in another
        # order, so they agree to the fp32 reassociation bound, not bit for bit.
        _assert_same_mlp_embedding(tok[1, 5], model.pose_embed, pose[0, 1])
        _assert_same_mlp_embedding(tok[1, 6], model.ray_embed, rays[0, 1])
        assert model.build_tokens(x, cond_flags=(0, 0, 0))[:, 5:7].abs().max() == 0  # flags 0 -> zero tokens


def test_worldmirror_checkpoint_errors_name_the_tensors(tmp_path):
    model = _random_model(enable_cond=True)
    good = _wm_tensors(model)
    cases = {
        "missing": ({k: v for k, v in good.items() if k != "visual_geometry_transformer.global_blocks.1.mlp.fc2.bias"},
                    r"1 missing: visual_geometry_transformer\.global_blocks\.1\.mlp\.fc2\.bias"),
        "unexpected": ({**good, "visual_geometry_transformer.extra_token": torch.zeros(2), "decoder.w": torch.zeros(1)},
                       r"2 unexpected: decoder\.w, visual_geometry_transformer\.extra_token"),
        "shape": ({**good, "visual_geometry_transformer.pose_embed.0.weight": torch.zeros(64, 8)},
                  r"pose_embed\.0\.weight expected \[64, 7\] got \[64, 8\]"),
    }
    for name, (tensors, pattern) in cases.items():
        folder = _save_checkpoint(tmp_path / name, tensors, WM_CONFIG_JSON)
        with pytest.raises(TeacherError, match=pattern):
            build_teacher("worldmirror", weights=folder, compute_sha256=False)
    folder = _save_checkpoint(tmp_path / "cfg", good, {**WM_CONFIG_JSON, "rope_scaling": 2})
    with pytest.raises(TeacherError, match=r"does not know: \['rope_scaling'\]"):
        build_teacher("worldmirror", weights=folder, compute_sha256=False)
    folder = _save_checkpoint(tmp_path / "deeper", good, {**WM_CONFIG_JSON, "depth": 3})
    with pytest.raises(TeacherError, match=r"missing: visual_geometry_transformer\.frame_blocks\.2\."):
        build_teacher("worldmirror", weights=folder, compute_sha256=False)
    with pytest.raises(TeacherError, match="--teacher-weights"):
        build_teacher("worldmirror")
    with pytest.raises(TeacherError, match="do not exist"):
        build_teacher("worldmirror", weights=tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(TeacherError, match="holds none of"):
        build_teacher("worldmirror", weights=tmp_path / "empty")
    with pytest.raises(TeacherError, match="depth prior"):
        build_teacher("worldmirror", weights=tmp_path / "missing" / "model.safetensors", cond_flags=(1, 1, 1))


@pytest.mark.parametrize("fmt", ["safetensors", "pt"])
def test_vggt_loads_aggregator_names_and_matches(tmp_path, fmt):
    model = _random_model(enable_cond=False)
    rename = {"cam_token": "camera_token", "reg_token": "register_token"}
    sd = {f"aggregator.{rename.get(k, k)}": v for k, v in model.state_dict().items()}
    sd.update({"aggregator._resnet_mean": torch.zeros(1, 1, 3, 1, 1), "camera_head.trunk.0.norm1.weight": torch.ones(4),
               "track_head.feature_extractor.w": torch.ones(2)})
    cfg = {"img_size": 518, "patch_size": 14, "embed_dim": 64, "enable_camera": True, "enable_point": True,
           "enable_depth": True, "enable_track": True, "depth": 2, "num_heads": 4, "dino_depth": 1, "dino_num_heads": 4}
    folder = tmp_path / "VGGT-1B"
    if fmt == "safetensors":
        _save_checkpoint(folder, sd, cfg)
    else:
        folder.mkdir()
        torch.save(sd, folder / "model.pt")
        (folder / "config.json").write_text(json.dumps(cfg))
    teacher = build_teacher("vggt", weights=folder, compute_sha256=False)
    images, k, c2w = _frame_inputs(b=1)
    got = teacher(images, k, c2w)
    with torch.no_grad():
        ref = model.patch_features(images.permute(0, 1, 4, 2, 3).float() / 255.0)
    assert got.shape == (1, 3, 512, 128) and torch.equal(got, ref)
    assert teacher.info.patch_start_idx == 5 and "VGGT License" in teacher.info.license_name
    del sd["aggregator.register_token"]
    (tmp_path / "broken").mkdir()
    torch.save(sd, tmp_path / "broken" / "model.pt")
    (tmp_path / "broken" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(TeacherError, match=r"1 missing: aggregator\.register_token"):
        build_teacher("vggt", weights=tmp_path / "broken" / "model.pt", compute_sha256=False)


@pytest.mark.slow
def test_full_configuration_matches_the_released_parameter_counts():
    # Parameter counts of the released models' aggregators, counted from the official code: 916,227,072 and
    # 909,112,320.
    with torch.device("meta"):
        wm = VisualGeometryTransformer(GeometryTransformerConfig(enable_cond=True))
        vg = VisualGeometryTransformer(GeometryTransformerConfig(enable_cond=False))
    count = lambda m: sum(p.numel() for p in m.parameters())
    assert count(wm) == 916_227_072 and count(wm.patch_embed) == 304_372_736
    assert count(wm.frame_blocks) == 302_364_672 and count(wm.depth_embed) == 5_002_240
    assert count(vg) == 909_112_320
    assert wm.patch_start_idx == 7 and vg.patch_start_idx == 5
    # Tensor names of the released checkpoint (after the visual_geometry_transformer. prefix).
    names = set(wm.state_dict())
    for name in ("cam_token", "reg_token", "patch_embed.cls_token", "patch_embed.register_tokens",
                 "patch_embed.mask_token",
                 "patch_embed.patch_embed.proj.weight", "patch_embed.blocks.23.ls2.gamma", "patch_embed.norm.weight",
                 "frame_blocks.23.attn.q_norm.weight", "global_blocks.0.attn.k_norm.bias",
                 "global_blocks.23.mlp.fc2.weight",
                 "pose_embed.0.weight", "pose_embed.2.bias", "ray_embed.2.weight", "depth_embed.proj.2.fc1.weight"):
        assert name in names, name
    assert tuple(wm.state_dict()["patch_embed.pos_embed"].shape) == (1, 1370, 1024)


def test_depth_prior_is_normalised_per_view_and_added_to_patches():
    depth = torch.zeros(2, 28, 28)
    depth[0] = torch.linspace(1.0, 80.0, 28 * 28).reshape(28, 28)
    depth[0, :2] = 0.0  # invalid pixels stay 0
    d = normalize_depth(depth)
    assert d[0, :2].abs().max() == 0 and d[0].max() == 1.0 and d[0, 2:].min() == 0.0 and d[1].abs().max() == 0
    model = _random_model(enable_cond=True)
    images = torch.rand(1, 2, 3, 28, 28)
    with torch.no_grad():
        plain = model.build_tokens(images, cond_flags=(0, 0, 0))
        with_depth = model.build_tokens(images, depth=depth.unsqueeze(0), cond_flags=(0, 1, 0))
        want = model.depth_embed(d.unsqueeze(1))  # (2, 4, C)
    assert torch.allclose(with_depth[:, 7:] - plain[:, 7:], want, atol=1e-5)
    assert torch.equal(with_depth[:, :7], plain[:, :7])
