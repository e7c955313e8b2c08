"""How a plan becomes the scored ego states (latentwam.ego_tracking): NAVSIM's LQR tracker on a kinematic
bicycle model. The states agree with those NAVSIM's own simulator computed for seven plans (cruising, braking
to rest, a curve, a lane change, standing still, moving off, a jittery plan); each of the tracker's parts is
shown to matter by changing it and watching that agreement break."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from latentwam import ego_tracking as et

NAVSIM_STATES = json.loads((Path(__file__).parent / "data" / "navsim_tracker_states.json").read_text())["plans"]


def simulate(name: str, cfg: et.TrackerConfig = et.DEFAULT_TRACKER) -> tuple[np.ndarray, np.ndarray]:
    """Our (41, 11) states for one of NAVSIM's plans, and NAVSIM's."""
    p = NAVSIM_STATES[name]
    ours = et.track(np.array([p["poses"]]), np.array([p["velocity"]]), np.array([p["acceleration"]]), cfg)[0]
    return ours, np.array(p["states"])


@pytest.mark.parametrize("name", sorted(NAVSIM_STATES))
def test_the_simulated_states_are_navsims(name):
    ours, navsim = simulate(name)
    assert ours.shape == (41, et.NUM_STATE)
    # NAVSIM's states are stored to 1e-10; the two float64 computations differ by ~1e-12 (summation order)
    np.testing.assert_allclose(ours, navsim, rtol=0, atol=1e-8)


def test_all_plans_at_once_give_the_states_of_each_alone():
    names = sorted(NAVSIM_STATES)
    batch = et.track(np.array([NAVSIM_STATES[n]["poses"] for n in names]),
                     np.array([NAVSIM_STATES[n]["velocity"] for n in names]),
                     np.array([NAVSIM_STATES[n]["acceleration"] for n in names]))
    for i, n in enumerate(names):
        np.testing.assert_allclose(batch[i], simulate(n)[0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("change", [
    {"penalise_acceleration_differences": True},  # nuPlan's speed-fit regulariser instead of NAVSIM's
    {"tracking_horizon": 5},
    {"q_lateral": (1.0, 1.0, 0.0)},
    {"accel_time_constant_s": 0.0},
    {"steering_time_constant_s": 0.0},
    {"stopping_velocity_mps": 0.0},
])
def test_each_part_of_the_tracker_shows_in_the_states(change):
    cfg = dataclasses.replace(et.DEFAULT_TRACKER, **change)
    worst = max(float(np.abs(simulate(n, cfg)[0] - simulate(n, cfg)[1]).max()) for n in NAVSIM_STATES)
    assert worst > 1e-3, f"{change} left every plan's states as NAVSIM's"


def test_a_plan_at_the_current_speed_along_the_heading_is_driven_exactly():
    t = 0.5 * np.arange(1, 9)
    poses = np.stack([9.0 * t, 0 * t, 0 * t], -1)[None]
    s = et.track(poses, np.array([[9.0, 0.0]]), np.zeros((1, 2)))[0]
    np.testing.assert_allclose(s[:, et.X], 9.0 * 0.1 * np.arange(41), atol=1e-9)
    np.testing.assert_allclose(s[:, [et.Y, et.HEADING, et.STEERING, et.AX]], 0.0, atol=1e-9)


def test_the_reference_is_the_linear_interpolation_of_the_poses_from_the_current_pose():
    poses = np.array(NAVSIM_STATES["curve_kappa_0.05"]["poses"])[None]
    ref = et.reference_poses(poses)  # (1, 41, 3)
    np.testing.assert_allclose(ref[0, 0], 0.0)
    np.testing.assert_allclose(ref[0, 5::5], poses[0], atol=1e-12)  # every 0.5 s: the planned pose
    np.testing.assert_allclose(ref[0, 7], 0.6 * poses[0, 0] + 0.4 * poses[0, 1], atol=1e-12)  # 1.2 s: between
