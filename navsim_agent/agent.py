"""``LatentWAMAgent``: a trained Latent-WAM checkpoint as a NAVSIM agent, for ``run_pdm_score`` (docs/navsim_eval.md).

It plans from what navsim hands an agent, an ``AgentInput``, along the model's inference path (paper §3.4,
App. C): the SCWE encoder on the current frame's views, the ego encoder on the current ego status and the
command-selected trajectory decoder; no other frame, no LiDAR, no teacher. The views are cut from the raw
camera images by the cache build's own resize + centre crop (``cache.preprocess.preprocess_image``) with the
preprocessing and camera order the checkpoint recorded of its training cache, so the agent sees exactly the
crops ``wam-train predict`` reads from a cache of the same frames. (The planner reads no calibration: K' and the
extrinsics feed only the geometry teacher at build time.)

With the NAVSIM devkit importable (v1.x for navtest PDMS, v2.x for EPDMS) it subclasses navsim's
``AbstractAgent`` and returns navsim's ``Trajectory``; without it, the same class on ``torch.nn.Module``
with this package's dataclasses of the same
fields (``navsim_agent.navsim_types``).
"""

from __future__ import annotations

import inspect
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cache import sample as contract
from cache.preprocess import PreprocessConfig, preprocess_from_record, preprocess_image
from latentwam.checkpoint import load_trained_model
from wamcore.device import resolve_device

from . import navsim_types as nt
from .errors import AgentError, AgentInputError

NAVSIM_NUM_HISTORY_FRAMES = 4
"""History frames of an AgentInput in navsim's scene filters (navtest, navhard, the challenge splits): 1.5 s
at 2 Hz, the current frame last."""


class LatentWAMAgent(nt.AbstractAgent):
    """A Latent-WAM checkpoint planning NAVSIM's 8 poses at 0.5 s from the current L0/F0/R0 images and ego status.

    Args:
        checkpoint_path: a training checkpoint (``step-*.pt``) or a run directory (its latest checkpoint).
        trajectory_sampling: navsim's TrajectorySampling; must be 8 poses at 0.5 s (the model's output).
        device: ``auto`` (CUDA when available), ``cpu``, ``cuda`` or ``cuda:N``.
        bf16_on_cuda: plan under bfloat16 autocast on CUDA (the paper's inference precision, App. C); CPU
            always plans in float32.
        num_history_frames: history frames navsim's scene filter gives (the current one is the last).
    """

    requires_scene = False

    def __init__(self, checkpoint_path: str, trajectory_sampling: Any = None, device: str = "auto",
                 bf16_on_cuda: bool = True, num_history_frames: int = NAVSIM_NUM_HISTORY_FRAMES):
        sampling = trajectory_sampling if trajectory_sampling is not None else nt.TrajectorySampling(
            time_horizon=contract.NUM_TRAJECTORY_POSES * contract.POSE_INTERVAL_S,
            interval_length=contract.POSE_INTERVAL_S)
        if "trajectory_sampling" in inspect.signature(nt.AbstractAgent.__init__).parameters:
            super().__init__(trajectory_sampling=sampling)  # navsim v2: AbstractAgent keeps the sampling
        else:
            super().__init__()  # navsim v1.x: AbstractAgent(requires_scene=False); the agent keeps its sampling
            self._trajectory_sampling = sampling
        if (int(sampling.num_poses), float(sampling.interval_length)) != (contract.NUM_TRAJECTORY_POSES,
                                                                           contract.POSE_INTERVAL_S):
            raise AgentError(f"trajectory_sampling must be {contract.NUM_TRAJECTORY_POSES} poses at "
                             f"{contract.POSE_INTERVAL_S} s (the model's output), got {sampling.num_poses} poses "
                             f"at {sampling.interval_length} s")
        if isinstance(num_history_frames, bool) or not isinstance(num_history_frames, int) or num_history_frames < 1:
            raise AgentError(f"num_history_frames must be an integer >= 1, got {num_history_frames!r}")
        self.checkpoint_path = str(checkpoint_path)
        self.device = resolve_device(device, option="agent.device")
        self.bf16 = bool(bf16_on_cuda) and self.device.type == "cuda"
        self.num_history_frames = num_history_frames
        self.model: torch.nn.Module | None = None
        self.cameras: list[str] = []  # navsim camera fields, in the model's view order
        self.preprocess: PreprocessConfig | None = None

    def name(self) -> str:
        return "latent_wam_agent"

    def initialize(self) -> None:
        """Load the checkpoint (weights only: loading runs no code), its camera order and preprocessing."""
        if self.model is not None:
            return
        model, experiment, info = load_trained_model(self.checkpoint_path, device=self.device)
        where = info.get("path", self.checkpoint_path)
        if experiment.model.geometry.mode == "concat":
            raise AgentError("model.geometry.mode 'concat' plans from teacher features, which an agent does not "
                             "have; use a checkpoint trained with geometry mode 'distill' or 'off'", path=where)
        trained_on = info.get("trained_on") or {}
        cameras = trained_on.get("cameras")
        if not cameras or any(str(c).lower() not in nt.CAMERA_FIELDS for c in cameras):
            raise AgentError(f"the checkpoint records no usable camera order of its training cache (got "
                             f"{cameras!r}); it was written before checkpoints kept one: retrain or resume once",
                             path=where)
        self.preprocess = preprocess_from_record(trained_on.get("preprocess"), source=str(where))
        self.cameras = [str(c).lower() for c in cameras]
        self.model = model.eval()

    def get_sensor_config(self) -> Any:
        """The model's cameras at the current frame (history index ``num_history_frames - 1``) and nothing else:
        no other camera, no earlier frame, no LiDAR."""
        self.initialize()
        now = [self.num_history_frames - 1]
        return nt.SensorConfig(**{s: list(now) if s in self.cameras else False for s in nt.SENSOR_FIELDS})

    def compute_trajectory(self, agent_input: Any) -> Any:
        """navsim's Trajectory of 8 (x, y, heading) poses local to the current ego pose."""
        self.initialize()
        assert self.model is not None and self.preprocess is not None  # set by initialize
        images, ego_status, command = self._inputs(agent_input)
        autocast = torch.autocast("cuda", dtype=torch.bfloat16) if self.bf16 else nullcontext()
        with torch.no_grad(), autocast:
            out = self.model.plan_current(images, ego_status, command)  # type: ignore[operator]
        poses = out["trajectory"][0].float().cpu().numpy().astype(np.float32)  # (8, 3)
        return nt.Trajectory(poses, self._trajectory_sampling)

    def _inputs(self, agent_input: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(images uint8 (1, M, H, W, 3), ego status (1, 8), command (1,)) of the current frame, on the device."""
        assert self.preprocess is not None
        n_cams, n_ego = len(agent_input.cameras), len(agent_input.ego_statuses)
        if n_cams != self.num_history_frames or n_ego != self.num_history_frames:
            raise AgentInputError(f"the AgentInput has {n_cams} camera and {n_ego} ego-status frames, the agent "
                                  f"expects num_history_frames = {self.num_history_frames} (set "
                                  f"agent.num_history_frames to the scene filter's num_history_frames)")
        now = agent_input.cameras[-1]
        crops = []
        for name in self.cameras:
            image = getattr(now, name).image
            if image is None:
                raise AgentInputError(f"camera {name} of the current frame has no image: the scene loader must "
                                      f"use this agent's get_sensor_config()")
            crops.append(preprocess_image(np.asarray(image), self.preprocess))  # (H, W, 3) uint8
        ego = agent_input.ego_statuses[-1]
        row = contract.ego_status_row(ego.driving_command, ego.ego_velocity, ego.ego_acceleration)  # (8,)
        if not np.isfinite(row).all():
            raise AgentInputError(f"the current ego status is not finite: {row.tolist()}")
        images = torch.from_numpy(np.stack(crops))[None].to(self.device)  # (1, M, H, W, 3)
        status = torch.from_numpy(row)[None].to(self.device)  # (1, 8)
        command = torch.tensor([contract.command_index(ego.driving_command)], device=self.device)  # (1,)
        return images, status, command


def agent_config_path() -> Path:
    """The Hydra agent config to copy into navsim's ``agent`` config group (docs/navsim_eval.md)."""
    return Path(__file__).with_name("latent_wam_agent.yaml")
