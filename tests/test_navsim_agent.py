"""The NAVSIM agent plans exactly what ``wam-train predict`` plans, from raw logs and images.

The agent gets, for every token of a cache, the AgentInput navsim's scene loader would give it (history frames
included, only the sensors its SensorConfig asks for), built from the synthetic world's raw log pickles and
JPEGs; its trajectories must equal ``predict`` on the cache of the same frames to 1e-4 m (fp32, CPU): the same
preprocessing, camera order, ego-status layout and command, through the model's plan path. What the agent
asks for (its SensorConfig) is exactly what it uses: blanking any requested image is an error naming the
camera, changing anything it did not ask for changes nothing.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect

import numpy as np
import pytest
import yaml

from cache.index import read_samples_table
from latentwam.evaluate import predict
from navsim_agent import navsim_types as nt
from navsim_agent.agent import LatentWAMAgent, agent_config_path
from navsim_agent.agent_input import agent_input_from_log
from navsim_agent.errors import AgentError, AgentInputError
from navsim_io.logs import load_log

@pytest.fixture(scope="module")
def agent(trained_run):
    a = LatentWAMAgent(str(trained_run), device="cpu")
    a.initialize()
    return a


def _inputs(demo_dataset, cache_path, agent, tokens=None):
    """token -> AgentInput built from the raw log and images, with the agent's own SensorConfig."""
    table = read_samples_table(cache_path)
    pairs = [(t, log) for t, log in zip(table.token, table.log) if tokens is None or t in tokens]
    sc = agent.get_sensor_config()
    return {t: agent_input_from_log(demo_dataset.logs_dir / f"{log}.pkl", demo_dataset.sensor_root, t,
                                    sensor_config=sc) for t, log in pairs}


def _plans(agent, inputs):
    return {t: agent.compute_trajectory(ai) for t, ai in inputs.items()}


@pytest.mark.slow
def test_agent_trajectories_equal_predict_on_the_cache_for_every_token(demo_dataset, trainer_cache, trained_run, agent):
    path = trainer_cache[0]
    expected = predict(str(trained_run), str(path))  # token -> (8, 3), batches of 8 from the cache's crops
    plans = _plans(agent, _inputs(demo_dataset, path, agent))
    assert set(plans) == set(expected) and len(plans) >= 20
    worst = 0.0
    for token, traj in plans.items():
        assert isinstance(traj, nt.Trajectory) and traj.poses.dtype == np.float32 and traj.poses.shape == (8, 3)
        assert traj.trajectory_sampling.num_poses == 8 and traj.trajectory_sampling.interval_length == 0.5
        worst = max(worst, float(np.abs(traj.poses - expected[token]).max()))
    assert worst < 1e-4, worst
    # The comparison can fail: the same inputs with the views in another order plan something else.
    swapped = LatentWAMAgent(str(trained_run), device="cpu")
    swapped.initialize()
    swapped.cameras = swapped.cameras[::-1]
    token = next(iter(plans))
    other = swapped.compute_trajectory(_inputs(demo_dataset, path, agent, {token})[token]).poses
    assert float(np.abs(other - expected[token]).max()) > 1e-3


def test_sensor_config_asks_for_exactly_the_cameras_and_frame_the_agent_uses(demo_dataset, trainer_cache, agent):
    sc = agent.get_sensor_config()
    # navsim's 4 history frames, the current one last: L0, F0, R0 of index 3, nothing else, no LiDAR.
    assert {f.name: getattr(sc, f.name) for f in dataclasses.fields(sc)} == {
        "cam_f0": [3], "cam_l0": [3], "cam_l1": False, "cam_l2": False, "cam_r0": [3], "cam_r1": False,
        "cam_r2": False, "cam_b0": False, "lidar_pc": False}
    assert agent.cameras == ["cam_l0", "cam_f0", "cam_r0"]  # the training cache's view order
    token = read_samples_table(trainer_cache[0]).token[0]
    ai = _inputs(demo_dataset, trainer_cache[0], agent, {token})[token]
    # The scene loader loads only what was asked for: earlier frames and other cameras have no image.
    assert all(getattr(c, f).image is None for c in ai.cameras[:-1] for f in nt.CAMERA_FIELDS)
    assert [f for f in nt.CAMERA_FIELDS if getattr(ai.cameras[-1], f).image is not None] == ["cam_f0", "cam_l0",
                                                                                             "cam_r0"]
    base = agent.compute_trajectory(ai).poses
    # Anything it did not ask for changes nothing (noise images in the other cameras and earlier frames) ...
    rng = np.random.default_rng(0)
    h, w = ai.cameras[-1].cam_f0.image.shape[:2]
    for cams in ai.cameras[:-1]:
        for f in nt.CAMERA_FIELDS:
            getattr(cams, f).image = rng.integers(0, 255, (h, w, 3), np.uint8)
    for f in ("cam_l1", "cam_b0", "cam_r2"):
        getattr(ai.cameras[-1], f).image = rng.integers(0, 255, (h, w, 3), np.uint8)
    np.testing.assert_array_equal(agent.compute_trajectory(ai).poses, base)
    # ... and each camera it asked for is needed: without its image the agent says which one is missing.
    for f in ("cam_l0", "cam_f0", "cam_r0"):
        kept = getattr(ai.cameras[-1], f).image
        getattr(ai.cameras[-1], f).image = None
        with pytest.raises(AgentInputError, match=f"camera {f} of the current frame has no image"):
            agent.compute_trajectory(ai)
        getattr(ai.cameras[-1], f).image = kept


def test_agent_input_follows_navsim_conventions(demo_dataset, trainer_cache, agent):
    table = read_samples_table(trainer_cache[0])
    token, log = table.token[3], table.log[3]
    ai = _inputs(demo_dataset, trainer_cache[0], agent, {token})[token]
    assert len(ai.ego_statuses) == len(ai.cameras) == len(ai.lidars) == 4
    now = ai.ego_statuses[-1]
    np.testing.assert_allclose(now.ego_pose, 0.0, atol=1e-6)  # poses local to the current frame
    assert now.ego_pose.dtype == now.ego_velocity.dtype == np.float32 and now.in_global_frame is False
    assert ai.ego_statuses[0].ego_pose[0] < 0  # 1.5 s ago the ego was behind (the demo ego drives forward)
    log_path = demo_dataset.logs_dir / f"{log}.pkl"
    first = load_log(log_path)[0]["token"]  # the log's first frame: nothing before it
    with pytest.raises(AgentInputError, match="fewer than 4 history frames"):
        agent_input_from_log(log_path, demo_dataset.sensor_root, first, sensor_config=agent.get_sensor_config())
    with pytest.raises(AgentInputError, match="is not a frame of this log"):
        agent_input_from_log(log_path, demo_dataset.sensor_root, "f" * 16, sensor_config=agent.get_sensor_config())


def test_agent_refuses_what_it_cannot_plan(trained_run, agent):
    with pytest.raises(AgentError, match="8 poses at 0.5 s"):
        LatentWAMAgent(str(trained_run), trajectory_sampling=nt.TrajectorySampling(num_poses=10, interval_length=0.1))
    ai = nt.AgentInput(ego_statuses=[], cameras=[], lidars=[])
    with pytest.raises(AgentInputError, match="num_history_frames"):
        agent.compute_trajectory(ai)


def test_hydra_agent_config_fits_the_agent():
    cfg = yaml.safe_load(agent_config_path().read_text())
    module, name = cfg["_target_"].rsplit(".", 1)
    assert getattr(importlib.import_module(module), name) is LatentWAMAgent
    params = inspect.signature(LatentWAMAgent.__init__).parameters
    keys = set(cfg) - {"_target_", "_convert_"}
    assert keys <= set(params) and cfg["checkpoint_path"] == "???"  # Hydra's mandatory value
    sampling = cfg["trajectory_sampling"]
    assert sampling["_target_"] == "nuplan.planning.simulation.trajectory.trajectory_sampling.TrajectorySampling"
    s = nt.OwnTrajectorySampling(time_horizon=sampling["time_horizon"], interval_length=sampling["interval_length"])
    assert (s.num_poses, s.interval_length) == (8, 0.5)
