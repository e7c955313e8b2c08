"""The cameras must matter: a tiny Latent-WAM fits a world that only its images explain.

Every sample of these synthetic batches has the SAME ego status and driving command; only the camera images
(real uint8 patterns, one per sample) and the targets differ. A model whose plan (or world-model prediction)
does not depend on the images gives one output for all samples, so its loss is bounded below by a number
computed from the targets alone:

* L_traj (L1): the best single trajectory is the per-coordinate median of the targets; its L1 is the
  image-blind floor.
* L_wm (MSE): the best single prediction is the per-coordinate mean of the targets; its MSE is their variance
  across samples, so ``L_wm / var`` >= 1 for any image-blind predictor, whatever the targets' scale.

The trained model must get far below these floors. Each test also runs sabotaged copies (the vision path cut
by monkeypatching a module's forward) and asserts that they do NOT get below, which shows the metric and the
thresholds can fail: cutting the vision path in the library makes the un-sabotaged cases fail the same way.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from latentwam.config import load_experiment
from latentwam.losses import LossConfig, compute_losses
from latentwam.model import LatentWAM, ema_momentum

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "configs" / "demo.yaml"

# configs/demo.yaml shrunk to a model that trains a few hundred steps in seconds on one core: 2 cameras of
# 28 x 56 crops (2 x 4 patches of 14 px), a 1-block ViT of width 32, one decoder layer, no geometry teacher.
TINY = [
    "model.latent_dim=32", "model.num_cameras=2",
    "model.encoder.depth=1", "model.encoder.embed_dim=32", "model.encoder.num_heads=2",
    "model.encoder.mlp_ratio=2.0", "model.encoder.crop_hw=[28,56]", "model.encoder.num_scene_queries=4",
    "model.encoder.projection_hidden_dim=32", "model.encoder.pretrained_weights=null",
    "model.geometry.mode=off",
    "model.world_model.num_layers=1", "model.world_model.num_heads=2", "model.world_model.ffn_dim=64",
    "model.trajectory.num_layers=1", "model.trajectory.num_heads=2", "model.trajectory.ffn_dim=64",
    "model.trajectory.head_hidden_dim=32",
    "model.ego.supervision=false", "model.ego.decoder_hidden_dim=32",
]
NUM_SAMPLES = 4
# Every sample: driving command "forward", 5 m/s straight ahead, no acceleration ([cmd one-hot, vx, vy, ax, ay]).
EGO_STATUS = (0.0, 1.0, 0.0, 0.0, 5.0, 0.0, 0.0, 0.0)
FORWARD = 1


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread: these tensors are tiny, and extra threads competing for busy cores made the file
    ~15x slower (4 minutes instead of 15 s with 2 threads on a loaded 2-core machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny_model_config(*overrides: str):
    return load_experiment(DEMO, [*TINY, *overrides]).model


def pattern_images(sample: int, *, shift: int, num_cameras: int, hw: tuple[int, int]) -> torch.Tensor:
    """uint8 (M, H, W, 3): vertical stripes whose colours and period depend on the sample (and the camera),
    rolled ``shift`` pixels to the right."""
    h, w = hw
    g = torch.Generator().manual_seed(100 + sample)
    views = []
    for _cam in range(num_cameras):
        fg, bg = torch.randint(0, 256, (2, 3), generator=g, dtype=torch.uint8)
        period = 4 + 3 * sample
        stripe = (torch.arange(w) % period) < period // 2  # (W,)
        img = torch.where(stripe[None, :, None], fg, bg).expand(h, w, 3)
        views.append(torch.roll(img, shifts=shift, dims=1))
    return torch.stack(views)


def target_trajectories() -> torch.Tensor:
    """(4, 8, 3) poses at 0.5 s steps: straight at 5 m/s, left and right arcs at 0.3 rad/s, standing still."""
    t = 0.5 * torch.arange(1, 9, dtype=torch.float32)
    v, yaw_rate = 5.0, 0.3
    straight = torch.stack([v * t, torch.zeros_like(t), torch.zeros_like(t)], dim=-1)
    r = v / yaw_rate
    left = torch.stack([r * torch.sin(yaw_rate * t), r * (1 - torch.cos(yaw_rate * t)), yaw_rate * t], dim=-1)
    right = left * torch.tensor([1.0, -1.0, -1.0])
    stop = torch.zeros_like(straight)
    return torch.stack([straight, left, right, stop])


def make_batch(cfg, frame_shifts: tuple[int, ...]) -> dict[str, torch.Tensor]:
    """A batch in ``CacheReader.get_batch``'s layout: frame k of sample i is sample i's pattern rolled by
    ``frame_shifts[k]`` pixels; ego status and command are the same for every sample and frame."""
    t, m, hw = cfg.num_frames, cfg.num_cameras, tuple(cfg.encoder.crop_hw)
    assert len(frame_shifts) == t
    images = torch.stack([
        torch.stack([pattern_images(i, shift=s, num_cameras=m, hw=hw) for s in frame_shifts])
        for i in range(NUM_SAMPLES)
    ])  # (B, T, M, H, W, 3)
    b = NUM_SAMPLES
    return {
        "images": images,
        "ego_status": torch.tensor(EGO_STATUS).expand(b, t, 8).clone(),
        "frame_mask": torch.ones(b, t, dtype=torch.bool),
        "ego_valid": torch.ones(b, t, dtype=torch.bool),
        "trajectory": target_trajectories(),
        "trajectory_valid": torch.ones(b, dtype=torch.bool),
        "command": torch.full((b,), FORWARD, dtype=torch.long),
        "current_index": torch.full((b,), cfg.current_index, dtype=torch.long),
    }


def image_blind_l1(targets: torch.Tensor) -> float:
    """The least L1 (mean over samples, poses, coordinates) of one trajectory predicted for every sample:
    the per-coordinate median minimises each coordinate's summed absolute error."""
    median = targets.median(dim=0).values  # a middle value; with an even count any value between is as good
    return float((targets - median).abs().mean())


def pairwise_l1(traj: torch.Tensor) -> torch.Tensor:
    """(B, B) mean absolute difference between the trajectories of samples i and j."""
    return (traj[:, None] - traj[None, :]).abs().mean(dim=(-2, -1))


def off_diagonal(mat: torch.Tensor) -> torch.Tensor:
    return mat[~torch.eye(mat.shape[0], dtype=torch.bool)]


def train(model: LatentWAM, batch: dict, loss_cfg: LossConfig, *, steps: int, lr: float, term: str) -> None:
    """Full-batch AdamW on the few samples, gradient clipping and the EMA update as the trainer does them."""
    opt = torch.optim.AdamW(model.optimizer_param_groups(0.0), lr=lr)
    model.train()
    for step in range(steps):
        loss = compute_losses(model(batch), batch, loss_cfg)[term]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        model.update_ema(ema_momentum(step, steps, model.config.ema))
    model.eval()


# ------------------------------------------------------------------------------------------ the planner


def _encoder_zeros(model: LatentWAM, monkeypatch) -> None:
    """The encoder's tokens replaced by zeros: no image information (and no gradient) reaches the planner."""
    inner = model.encoder.forward
    monkeypatch.setattr(model.encoder, "forward",
                        lambda *a, **k: {n: torch.zeros_like(v) for n, v in inner(*a, **k).items()})


def _encoder_batch_mean(model: LatentWAM, monkeypatch) -> None:
    """The encoder's tokens replaced by their mean over the batch: trainable and non-zero, but the same for
    every sample (dim 0 is B * T' frames; T' = 1 here, the world model is off)."""
    inner = model.encoder.forward
    monkeypatch.setattr(model.encoder, "forward", lambda *a, **k: {
        n: v.mean(dim=0, keepdim=True).expand_as(v) for n, v in inner(*a, **k).items()})


def _decoder_ego_only(model: LatentWAM, monkeypatch) -> None:
    """The trajectory decoder cross-attends to the ego token only (the last world-status token), not to
    the scene tokens / patch tokens."""
    inner = model.trajectory_decoder.forward
    monkeypatch.setattr(model.trajectory_decoder, "forward", lambda memory, command: inner(memory[:, -1:], command))


SABOTAGE = {"none": None, "encoder_zeros": _encoder_zeros, "encoder_batch_mean": _encoder_batch_mean,
            "decoder_ego_only": _decoder_ego_only}
PLAN_STEPS, PLAN_LR = 150, 3e-3
FIT_FRACTION = 0.25  # trained L_traj must be below this fraction of the image-blind floor
SEPARATION = 0.5  # every pair of predictions at least this fraction of the closest pair of targets apart
SAME = 1e-4  # metres / radians: image-blind predictions are equal up to float rounding


@pytest.mark.slow
@pytest.mark.parametrize("sabotage", list(SABOTAGE))
@pytest.mark.parametrize("use_scene_queries", [True, False], ids=["scene_queries", "patch_tokens"])
def test_planner_fits_a_world_only_the_images_explain(use_scene_queries, sabotage, monkeypatch):
    # World model off: the plan reads only the current frame, so one frame per sample is all it needs.
    cfg = tiny_model_config("model.world_model.enabled=false", "model.world_model.frame_offsets=[0]",
                            f"model.encoder.use_scene_queries={str(use_scene_queries).lower()}")
    batch = make_batch(cfg, frame_shifts=(0,))
    targets = batch["trajectory"]
    floor = image_blind_l1(targets)
    target_gap = float(off_diagonal(pairwise_l1(targets)).min())
    assert floor > 1.0 and target_gap > 1.0  # the four manoeuvres are metres apart

    torch.manual_seed(0)
    model = LatentWAM(cfg, load_weights=False)
    cut = SABOTAGE[sabotage]
    if cut is not None:
        cut(model, monkeypatch)
    loss_cfg = LossConfig()
    train(model, batch, loss_cfg, steps=PLAN_STEPS, lr=PLAN_LR, term="traj")
    with torch.no_grad():
        loss = float(compute_losses(model(batch), batch, loss_cfg)["traj"])
        gaps = off_diagonal(pairwise_l1(model.plan(batch)["trajectory"]))
    report = (f"L_traj {loss:.4f}, image-blind floor {floor:.4f}, prediction gaps {min(gaps):.4f}..{max(gaps):.4f}"
              f" (targets' closest pair {target_gap:.4f})")
    print(report)
    if sabotage == "none":
        assert loss < FIT_FRACTION * floor, report
        assert float(gaps.min()) > SEPARATION * target_gap, report
    else:
        assert loss > 0.9 * floor, report
        assert float(gaps.max()) < SAME, report


# -------------------------------------------------------------------------------------- the world model


def wm_fit(model: LatentWAM, batch: dict, loss_cfg: LossConfig) -> tuple[float, float]:
    """(L_wm, variance of its EMA targets across samples), both averaged over frames, tokens and channels.

    An image-blind prediction is one value per coordinate for all samples; the best such value is the
    targets' mean, whose MSE is their variance: ``L_wm / variance`` >= 1 for any image-blind predictor."""
    with torch.no_grad():
        out = model(batch)
        loss = float(compute_losses(out, batch, loss_cfg)["wm"])
        variance = float(out["world_target"].float().var(dim=0, unbiased=False).mean())
    return loss, variance


WM_STEPS, WM_LR = 150, 3e-3
WM_FIT_RATIO = 0.25  # trained L_wm / target variance must be below this; image-blind predictors are >= 1
NO_COLLAPSE = 0.2  # the targets' spread across samples must keep at least this fraction of its start value


@pytest.fixture(scope="module")
def world_model_runs():
    """Two identical training runs of the world model alone (L_wm the only loss) on samples whose frame 1
    (+2 s) is their frame 0 pattern shifted one patch to the right: 'normal' sees frame 0's images,
    'grey_current' has frame 0 replaced by mid-grey for every sample, so its prediction cannot depend on
    the sample. Returns {run: (L_wm before, variance before, L_wm after, variance after)}."""
    cfg = tiny_model_config("model.world_model.frame_offsets=[0,4]")
    loss_cfg = LossConfig(traj_weight=0.0, wm_weight=1.0, ego_weight=0.0, align_weight=0.0)
    runs = {}
    for name in ("normal", "grey_current"):
        batch = make_batch(cfg, frame_shifts=(0, 14))
        if name == "grey_current":
            batch["images"][:, cfg.current_index] = 128
        torch.manual_seed(0)
        model = LatentWAM(cfg, load_weights=False)
        start = wm_fit(model, batch, loss_cfg)
        train(model, batch, loss_cfg, steps=WM_STEPS, lr=WM_LR, term="wm")
        runs[name] = (*start, *wm_fit(model, batch, loss_cfg))
        print(name, "L_wm %.5f var %.5f -> L_wm %.5f var %.5f" % runs[name])
    return runs


@pytest.mark.slow
def test_world_model_predicts_the_next_frame_from_the_images(world_model_runs):
    wm0, var0, wm1, var1 = world_model_runs["normal"]
    # The EMA targets still tell the samples apart: a collapsed (constant) encoder would make L_wm small
    # without predicting anything, and would also shrink this variance towards 0.
    assert var1 > NO_COLLAPSE * var0 > 0, (var0, var1)
    assert wm1 < WM_FIT_RATIO * var1, (wm1, var1)
    assert wm1 < 0.25 * wm0, (wm0, wm1)
    sab_wm1 = world_model_runs["grey_current"][2]
    assert wm1 < 0.5 * sab_wm1, (wm1, sab_wm1)


@pytest.mark.slow
def test_world_model_cannot_predict_without_the_current_images(world_model_runs):
    """The sabotaged run shows the ratio above is a real test: with the context frame grey it stays >= 1."""
    _wm0, var0, wm1, var1 = world_model_runs["grey_current"]
    assert var1 > NO_COLLAPSE * var0 > 0, (var0, var1)
    assert wm1 > 0.9 * var1, (wm1, var1)
