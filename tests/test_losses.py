"""Latent-WAM losses (paper §3.5): weights, each term's math, and the masks each term is averaged over."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from latentwam.config import load_experiment
from latentwam.losses import LossConfig, compute_losses, loss_masks, valid_fractions
from wamcore.config import ConfigError
from wamcore.rigid import wrap_angle

ROOT = Path(__file__).resolve().parents[1]
B, T, M, S, DG, L, D = 2, 4, 3, 6, 8, 5, 4


def fake(seed: int = 0, *, b: int = B) -> tuple[dict, dict]:
    """Model outputs and a batch with the shapes LatentWAM.forward / CacheReader.get_batch produce."""
    g = torch.Generator().manual_seed(seed)
    ego = torch.randn(b, T, 8, generator=g)
    cmd = torch.randint(0, 4, (b, T), generator=g)
    ego[..., :4] = F.one_hot(cmd, 4).float()
    batch = {
        "features": torch.randn(b, T, M, S, DG, generator=g).half(),
        "ego_status": ego,
        "frame_mask": torch.ones(b, T, dtype=torch.bool),
        "ego_valid": torch.ones(b, T, dtype=torch.bool),
        "trajectory": torch.randn(b, 8, 3, generator=g),
        "trajectory_valid": torch.ones(b, dtype=torch.bool),
        "command": cmd[:, 1].clone(),
        "current_index": torch.ones(b, dtype=torch.long),
    }
    cands = torch.randn(b, 4, 8, 3, generator=g, requires_grad=True)
    outputs = {
        "trajectory_candidates": cands,
        "trajectory": cands[torch.arange(b), batch["command"]],
        "geometry_pred": torch.randn(b, T, M, S, DG, generator=g, requires_grad=True),
        "geometry_frames": torch.arange(T),
        "world_pred": torch.randn(b, T - 1, L, D, generator=g, requires_grad=True),
        "world_target": torch.randn(b, T - 1, L, D, generator=g),
        "ego_command_logits": torch.randn(b, T - 1, 4, generator=g, requires_grad=True),
        "ego_velocity": torch.randn(b, T - 1, 2, generator=g, requires_grad=True),
        "ego_acceleration": torch.randn(b, T - 1, 2, generator=g, requires_grad=True),
    }
    return outputs, batch


def _l1(diff: torch.Tensor) -> torch.Tensor:
    """Reference L_traj of a (..., 8, 3) difference: heading wrapped with numpy, mean of the absolute values."""
    d = diff.detach().clone()
    d[..., 2] = torch.from_numpy(wrap_angle(d[..., 2].numpy())).float()
    return d.abs().mean()


def test_paper_weights_and_total():
    cfg = load_experiment(ROOT / "configs" / "paper.yaml").loss
    assert (cfg.traj_weight, cfg.align_weight, cfg.wm_weight, cfg.ego_weight) == (1.0, 0.1, 0.2, 0.1)
    assert LossConfig() == cfg
    out, batch = fake()
    terms = compute_losses(out, batch, cfg)
    assert set(terms) == {"traj", "align", "wm", "ego", "ego_command", "ego_velocity", "ego_acceleration", "total"}
    torch.testing.assert_close(terms["ego"], terms["ego_command"] + terms["ego_velocity"] + terms["ego_acceleration"])
    expected = terms["traj"] + 0.1 * terms["align"] + 0.2 * terms["wm"] + 0.1 * terms["ego"]
    torch.testing.assert_close(terms["total"], expected)
    # weights act linearly: doubling one weight adds exactly that term once more
    doubled = compute_losses(out, batch, LossConfig(wm_weight=0.4))
    torch.testing.assert_close(doubled["total"] - terms["total"], 0.2 * terms["wm"])
    zero = compute_losses(out, batch, LossConfig(align_weight=0.0, wm_weight=0.0, ego_weight=0.0))
    torch.testing.assert_close(zero["total"], terms["traj"])
    with pytest.raises(ConfigError, match="loss.wm_weight"):
        LossConfig(wm_weight=-1.0)


def test_trajectory_l1_uses_only_the_selected_candidate():
    out, batch = fake(1)
    terms = compute_losses(out, batch, LossConfig())
    torch.testing.assert_close(terms["traj"], _l1(out["trajectory"] - batch["trajectory"]))
    terms["traj"].backward()
    grad = out["trajectory_candidates"].grad  # (B, K, 8, 3)
    for b in range(B):
        for k in range(4):
            assert (grad[b, k].abs().sum() > 0) == (k == int(batch["command"][b]))


def test_alignment_is_one_minus_cosine_of_layernormed_features():
    out, batch = fake(2)
    teacher = batch["features"].float()
    out["geometry_pred"] = teacher.clone().requires_grad_(True)
    assert compute_losses(out, batch, LossConfig())["align"].item() == pytest.approx(0.0, abs=1e-5)
    # LayerNorm (no affine) per token: a per-token scale and shift of the prediction changes nothing
    out["geometry_pred"] = (3.0 * teacher + 2.0).requires_grad_(True)
    assert compute_losses(out, batch, LossConfig())["align"].item() == pytest.approx(0.0, abs=1e-5)
    out["geometry_pred"] = (-teacher).requires_grad_(True)
    assert compute_losses(out, batch, LossConfig())["align"].item() == pytest.approx(2.0, abs=1e-5)
    # reference: mean over every patch of 1 - cos(LN(x), LN(y))
    out, batch = fake(3)
    pred, tea = out["geometry_pred"], batch["features"].float()
    ref = 1 - F.cosine_similarity(F.layer_norm(pred, (DG,)), F.layer_norm(tea, (DG,)), dim=-1)
    torch.testing.assert_close(compute_losses(out, batch, LossConfig())["align"], ref.mean())


def test_invalid_frames_are_masked_everywhere():
    out, batch = fake(4)
    base = compute_losses(out, batch, LossConfig())
    # Frame 3 (offset +8) of sample 0 has no images: its features are NaN (never written) and its predictions
    # garbage. Its ego status is still known (the log has the frame).
    batch["frame_mask"][0, 3] = False
    batch["features"][0, 3] = float("nan")
    terms = compute_losses(out, batch, LossConfig())
    assert all(torch.isfinite(v) for v in terms.values())
    pred, tea = out["geometry_pred"], batch["features"].float()
    cos = F.cosine_similarity(F.layer_norm(pred, (DG,)), F.layer_norm(tea, (DG,)), dim=-1)  # (B, T, M, S)
    valid = batch["frame_mask"][:, :, None, None].expand_as(cos)
    torch.testing.assert_close(terms["align"], (1 - cos)[valid].mean())
    wm_valid = batch["frame_mask"][:, 1:]
    err = (out["world_pred"] - out["world_target"]).pow(2).mean(dim=(-2, -1))  # (B, T-1)
    torch.testing.assert_close(terms["wm"], err[wm_valid].mean())
    vel = (out["ego_velocity"] - batch["ego_status"][:, 1:, 4:6]).pow(2).mean(-1)
    torch.testing.assert_close(terms["ego_velocity"], vel.mean())  # images are not needed for L_ego
    assert terms["traj"] == base["traj"] and terms["ego"] == base["ego"]
    # masked entries receive no gradient and cannot make gradients NaN
    terms["total"].backward()
    for name in ("geometry_pred", "world_pred", "ego_velocity", "ego_command_logits"):
        g = out[name].grad
        assert torch.isfinite(g).all(), name
    assert out["geometry_pred"].grad[0, 3].abs().sum() == 0
    assert out["world_pred"].grad[0, 2].abs().sum() == 0
    assert out["ego_velocity"].grad[0, 2].abs().sum() > 0
    # changing masked predictions does not change the loss
    with torch.no_grad():
        out["world_pred"][0, 2] += 100.0
        out["geometry_pred"][0, 3] *= -1
    again = compute_losses(out, batch, LossConfig())
    torch.testing.assert_close(again["total"], terms["total"])


# (batch edit, prediction whose gradient must vanish, terms that must change): one validity bit off each.
_PRED = {"traj": "trajectory_candidates", "align": "geometry_pred", "wm": "world_pred", "ego": "ego_velocity"}


def _off_target(batch):
    batch["trajectory_valid"][0] = False  # sample 0's log ends before the 4 s target


def _off_current_frame(batch):
    batch["frame_mask"][0, 1] = False  # sample 0's current frame has a missing camera


def _off_future_images(batch):
    batch["frame_mask"][0, 3] = False  # sample 0's +8 frame has no images


def _off_ego(batch):
    batch["ego_valid"][0, 3] = False  # sample 0's +8 frame is not in the log


CASES = [
    (_off_target, {"traj": (0,)}),
    (_off_current_frame, {"traj": (0,), "align": (0, 1), "wm": (0, 0)}),
    (_off_future_images, {"align": (0, 3), "wm": (0, 2)}),
    (_off_ego, {"ego": (0, 2)}),
]


def _grads(out, batch, cfg=LossConfig()):
    terms = compute_losses(out, batch, cfg)
    grads = {}
    for name, key in _PRED.items():
        out[key].grad = None
        terms[name].backward(retain_graph=True)
        g = out[key].grad
        grads[name] = g[torch.arange(B), batch["command"]] if name == "traj" else g
    return {k: v.detach() for k, v in terms.items()}, grads


@pytest.mark.parametrize("edit,masked", CASES, ids=lambda c: getattr(c, "__name__", ""))
def test_one_validity_bit_changes_exactly_its_terms(edit, masked):
    out, batch = fake(8)
    base, _ = _grads(out, batch)
    edit(batch)
    terms, grads = _grads(out, batch)
    for name in _PRED:
        if name not in masked:
            torch.testing.assert_close(terms[name], base[name], msg=name)
            continue
        assert terms[name] != base[name], name
        g = grads[name]
        assert g[masked[name]].abs().sum() == 0, name  # the masked unit gets no gradient
        keep = torch.ones(g.shape[:len(masked[name])], dtype=torch.bool)
        keep[masked[name]] = False
        assert (g[keep].flatten(1).abs().sum(-1) > 0).all(), name  # every other unit does


def test_traj_missing_camera_policy():
    out, batch = fake(9)
    _off_current_frame(batch)
    drop = compute_losses(out, batch, LossConfig())["traj"]
    keep = compute_losses(out, batch, LossConfig(traj_missing_camera="keep"))["traj"]
    diff = out["trajectory"] - batch["trajectory"]
    torch.testing.assert_close(drop, _l1(diff[1]))
    torch.testing.assert_close(keep, _l1(diff))
    batch["trajectory_valid"][0] = False  # a sample without a target is out whatever the policy
    torch.testing.assert_close(compute_losses(out, batch, LossConfig(traj_missing_camera="keep"))["traj"],
                               _l1(diff[1]))
    with pytest.raises(ConfigError, match="loss.traj_missing_camera"):
        LossConfig(traj_missing_camera="black")


def test_heading_difference_is_wrapped():
    out, batch = fake(10)
    pred = batch["trajectory"].clone()
    pred[..., 2] = -3.1
    batch["trajectory"][..., 2] = 3.1
    out["trajectory"] = pred.requires_grad_(True)
    # only the heading differs: the L1 is a third of |wrap(-3.1 - 3.1)| = 2 pi - 6.2 = 0.083 rad
    traj = compute_losses(out, batch, LossConfig())["traj"]
    assert 3 * traj.item() == pytest.approx(2 * torch.pi - 6.2, abs=1e-5)
    traj.backward()
    # descent goes the short way round: it lowers -3.1 towards -pi (= +pi), not up through 0 to +3.1
    assert (out["trajectory"].grad[..., 2] > 0).all()


def test_valid_fractions_count_the_units_each_term_averages_over():
    out, batch = fake(11)
    _off_current_frame(batch)
    _off_ego(batch)
    frac = {k: float(v) for k, v in valid_fractions(loss_masks(out, batch, LossConfig())).items()}  # 0-d tensors
    assert frac == pytest.approx({"valid_frac_traj": 1 / 2, "valid_frac_align": 7 / 8, "valid_frac_wm": 5 / 6,
                                  "valid_frac_ego": 5 / 6})


def test_ego_command_cross_entropy_and_missing_commands():
    out, batch = fake(5)
    cmd = batch["ego_status"][:, 1:, :4].argmax(-1)
    ref = F.cross_entropy(out["ego_command_logits"].flatten(0, 1), cmd.flatten())
    terms = compute_losses(out, batch, LossConfig())
    torch.testing.assert_close(terms["ego_command"], ref)
    # a frame whose one-hot is all zero (no command recorded) is left out of the CE only
    batch["ego_status"][1, 2, :4] = 0
    keep = torch.ones(B, T - 1, dtype=torch.bool)
    keep[1, 1] = False
    ce = F.cross_entropy(out["ego_command_logits"].flatten(0, 1), cmd.flatten(), reduction="none").view(B, T - 1)
    torch.testing.assert_close(compute_losses(out, batch, LossConfig())["ego_command"], ce[keep].mean())


def test_absent_heads_are_absent_terms():
    out, batch = fake(6)
    for key in ("geometry_pred", "world_pred", "ego_command_logits"):
        out.pop(key)
    terms = compute_losses(out, batch, LossConfig())
    assert set(terms) == {"traj", "total"}
    torch.testing.assert_close(terms["total"], terms["traj"])


def test_wm_target_layernorm_option():
    out, batch = fake(7)
    terms = compute_losses(out, batch, LossConfig(wm_target_layernorm=True))
    tgt = F.layer_norm(out["world_target"], (D,))
    torch.testing.assert_close(terms["wm"], (out["world_pred"] - tgt).pow(2).mean())


def test_winner_take_all_trains_the_candidate_nearest_the_experts_final_pose():
    """``traj_mode_selection: winner_take_all`` (the public release's L_traj): the candidate whose final (x, y)
    is nearest in L1 gets the whole gradient, whatever the command; the plan itself stays the command's."""
    out, batch = fake(11)
    cands = out["trajectory_candidates"].detach().clone()
    target = batch["trajectory"]
    # Sample 0: candidate 2 ends on the expert's final pose (its other poses are far off); sample 1: candidate 3.
    for b, k in ((0, 2), (1, 3)):
        cands[b, k, -1, :2] = target[b, -1, :2] + 0.01
        cands[b, k, :-1] += 50.0
    out["trajectory_candidates"] = cands.requires_grad_(True)
    cfg = LossConfig(traj_mode_selection="winner_take_all", traj_wrap_heading=False)
    terms = compute_losses(out, batch, cfg)
    picked = cands[torch.arange(B), torch.tensor([2, 3])]
    torch.testing.assert_close(terms["traj"], (picked - target).abs().mean())
    terms["traj"].backward()
    grad = out["trajectory_candidates"].grad
    for b, best in ((0, 2), (1, 3)):
        assert [bool(grad[b, k].abs().sum() > 0) for k in range(4)] == [k == best for k in range(4)]
    # Without the wrap the heading difference is the plain one: +3.1 vs -3.1 costs 6.2, not 0.08.
    out, batch = fake(12)
    cands = torch.zeros(B, 4, 8, 3)
    batch["trajectory"] = torch.zeros(B, 8, 3)
    cands[..., 2], batch["trajectory"][..., 2] = 3.1, -3.1
    out["trajectory_candidates"] = cands
    plain = compute_losses(out, batch, cfg)["traj"]
    wrapped = compute_losses(out, batch, LossConfig(traj_mode_selection="winner_take_all"))["traj"]
    assert plain.item() == pytest.approx(6.2 / 3, rel=1e-5)
    assert wrapped.item() == pytest.approx((2 * torch.pi - 6.2) / 3, rel=1e-4)
    with pytest.raises(ConfigError, match="loss.traj_mode_selection"):
        LossConfig(traj_mode_selection="best")  # type: ignore[arg-type]


def test_time_axis_alignment_is_the_releases_two_minus_two_cosine_across_frames():
    """``align_cosine_axis: time``: both sides L2-normalised over channels, then 2 - 2 cos across the T frames
    of every (view, patch, channel): torch's cosine_similarity at its default dim=1 on (B, T, V, N, D)."""
    out, batch = fake(13)
    cfg = LossConfig(align_cosine_axis="time")
    pred, teacher = out["geometry_pred"], batch["features"].float()
    ref = 2 - 2 * F.cosine_similarity(F.normalize(pred, dim=-1), F.normalize(teacher, dim=-1)).mean()
    got = compute_losses(out, batch, cfg)["align"]
    torch.testing.assert_close(got, ref)
    assert not torch.allclose(got, compute_losses(out, batch, LossConfig())["align"])
    same = dict(out, geometry_pred=teacher.clone().requires_grad_(True))
    assert compute_losses(same, batch, cfg)["align"].item() == pytest.approx(0.0, abs=1e-5)
    # A sample with a frame without teacher features is left out whole (the cosine spans its frames); NaN
    # features there reach neither the loss nor the gradient.
    batch["frame_mask"][1, 2] = False
    batch["features"][1, 2] = float("nan")
    only0 = 2 - 2 * F.cosine_similarity(F.normalize(pred[:1], dim=-1), F.normalize(teacher[:1], dim=-1)).mean()
    masked = compute_losses(out, batch, cfg)["align"]
    torch.testing.assert_close(masked, only0)
    masked.backward()
    assert torch.isfinite(pred.grad).all() and pred.grad[1].abs().sum() == 0
