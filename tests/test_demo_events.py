"""The events world: stop gates and obstacles that only the cameras show shape the ego's next 4 s."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest
from click.testing import CliRunner

from demoworld import events as demo_events
from demoworld.dataset import write_demo_dataset
from demoworld.ego import FUTURE_EVENTS
from demoworld.errors import DemoDataError
from navsim_io.images import load_image
from navsim_io.logs import load_log, read_log
from pipeline.cli import main
from wamcore.rigid import ego2cam_matrix, project_points, quaternion_to_rotation


@pytest.fixture(scope="module")
def events_world(tmp_path_factory):
    """8 logs x 30 frames, front camera only (what the checks below look at), at a quarter of full size."""
    root = tmp_path_factory.mktemp("events_world")
    return write_demo_dataset(root, num_logs=8, frames_per_log=30, seed=2, image_size=(480, 270),
                              image_cameras=("CAM_F0",), workers=2)


@pytest.mark.slow
def test_world_is_recorded_and_the_cruise_world_stays_available(events_world, tmp_path):
    params = json.loads((events_world.root / "demo_world.json").read_text())
    assert params["world"] == "events" and params["events"] == demo_events.event_parameters()
    result = CliRunner().invoke(main, ["demo-data", str(tmp_path / "cruise"), "--logs", "2", "--frames-per-log", "14",
                                       "--image-size", "64x36", "--workers", "1", "--world", "cruise"])
    assert result.exit_code == 0, result.output
    cruise = json.loads((tmp_path / "cruise" / "demo_world.json").read_text())
    assert cruise["world"] == "cruise" and "events" not in cruise
    for path in (tmp_path / "cruise" / "navsim_logs" / "demo").glob("*.pkl"):
        frames = load_log(path)
        assert all(f["traffic_lights"] == [] for f in frames)
        assert all(set(f["anns"]["gt_names"]) <= {"vehicle"} for f in frames)
    with pytest.raises(DemoDataError, match="unknown world 'city'"):
        write_demo_dataset(tmp_path / "x", world="city")


def test_most_futures_are_shaped_by_events(events_world):
    labels = Counter(label for log in events_world.logs.values() for label in log.future_event)
    assert set(labels) <= set(FUTURE_EVENTS)
    total = sum(labels.values())
    assert labels["none"] / total < 0.2, labels
    assert labels["stop_gate"] / total > 0.1 and labels["lane_change"] / total > 0.1, labels
    kinds = Counter((e["kind"], e.get("red")) for log in events_world.logs.values() for e in log.events)
    assert kinds[("gate", True)] and kinds[("gate", False)] and kinds[("obstacle", None)], kinds


def _in_ego_frame(log, i: int, xy: np.ndarray) -> np.ndarray:
    x, y, heading = log.poses[i]
    c, s = np.cos(heading), np.sin(heading)
    d = np.asarray(xy) - [x, y]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


def test_the_ego_status_does_not_give_the_events_away(events_world):
    """Where a red gate or an obstacle shapes the next 4 s, the ego often still cruises (zero longitudinal
    acceleration, the lateral acceleration of the road alone): only the cameras can tell what comes."""
    hidden_stops = hidden_lane_changes = 0
    for log in events_world.logs.values():
        for i in range(len(log.tokens) - 8):
            v, (ax, _) = log.velocity[i, 0], log.acceleration[i]
            future = _in_ego_frame(log, i, log.poses[i + 8, :2])
            if log.future_event[i] == "stop_gate" and abs(ax) < 1e-9 and v > 5.0:  # cruising ...
                hidden_stops += future[0] < 4.0 * v - 3.0  # ... yet 3 m short of driving on at this speed by +4 s
            steady = abs(log.lane_offset[i] - log.lane_offset[i + 1]) < 1e-9  # not yet moving sideways
            if log.future_event[i] == "lane_change" and steady:
                # ... yet more than 1 m to the side 4 s later
                hidden_lane_changes += abs(log.lane_offset[i + 8] - log.lane_offset[i]) > 1.0
    assert hidden_stops >= 2 and hidden_lane_changes >= 3, (hidden_stops, hidden_lane_changes)


def test_red_gates_stop_the_ego_before_the_line_and_green_ones_do_not(events_world):
    stopped = 0
    for log in events_world.logs.values():
        for gate in (e for e in log.events if e["kind"] == "gate"):
            ahead = np.array([_in_ego_frame(log, i, gate["xy"])[0] for i in range(len(log.tokens))])
            near = np.abs(ahead) < 30.0
            if not near.any():
                continue
            speeds = log.velocity[near, 0]
            if not gate["red"]:
                assert speeds.min() >= demo_events.CRUISE_SPEED_RANGE[0]  # driven through at cruise speed
                continue
            at_rest = near & (log.velocity[:, 0] < 1e-6)
            if at_rest.any():
                # The rear axle rests STOP_BACK_M of path before the line (straight-line distance on a curve: a
                # few cm less); the barrier stays until the gate turns green.
                np.testing.assert_allclose(ahead[at_rest], demo_events.STOP_BACK_M, atol=0.1)
                assert (log.timestamps[at_rest] < gate["green_from_us"]).any()
                stopped += 1
    assert stopped >= 2


def _pixel(ds, log, i: int, point_global: np.ndarray) -> np.ndarray | None:
    """The CAM_F0 pixel (RGB) at a global 3-D point, with the calibration and pose the reader returns."""
    raw = load_log(ds.logs_dir / f"{log.name}.pkl")
    frame = read_log(ds.logs_dir / f"{log.name}.pkl", cameras=("CAM_F0",))[i]
    rot = quaternion_to_rotation(raw[i]["ego2global_rotation"])
    point_ego = (point_global - np.asarray(raw[i]["ego2global_translation"])) @ rot  # = rot.T @ (p - t)
    cam = frame.cameras["CAM_F0"]
    uv, z = project_points(cam.intrinsic, ego2cam_matrix(cam.sensor2lidar_rotation, cam.sensor2lidar_translation),
                           point_ego[None])
    (u, v), img = uv[0], load_image(ds.sensor_root, cam.data_path)
    h, w = img.shape[:2]
    if z[0] <= 0 or not (3 <= u < w - 3 and 3 <= v < h - 3):
        return None
    return img[int(v) - 1:int(v) + 2, int(u) - 1:int(u) + 2].reshape(-1, 3).mean(axis=0)  # 3x3 mean, RGB


@pytest.mark.slow
def test_the_front_camera_shows_the_gate_state_and_the_obstacles(events_world):
    """Project each gate's signal panel and each obstacle into CAM_F0 while it is 12-45 m ahead: the pixels
    there are red while the gate is red, green once it is green, orange on an obstacle. So the information
    the ego's future depends on is in the images (and the calibration agrees with them)."""
    ds, seen = events_world, Counter()
    for log in ds.logs.values():
        origin_z = load_log(ds.logs_dir / f"{log.name}.pkl")[0]["ego2global_translation"][2]
        for event in log.events:
            for i in range(len(log.tokens)):
                ahead = _in_ego_frame(log, i, event["xy"])[0]
                if not 12.0 <= ahead <= 45.0:
                    continue
                height = event["signal_height_m"] if event["kind"] == "gate" else event["size"][2] / 2
                rgb = _pixel(ds, log, i, np.array([*event["xy"], origin_z + height]))
                if rgb is None:
                    continue
                r, g, b = rgb
                if event["kind"] == "obstacle":
                    assert r > 120 and 40 < g < 0.75 * r and b < 0.3 * r, (log.name, i, rgb)
                    seen["obstacle"] += 1
                elif event["red"] and log.timestamps[i] < event["green_from_us"]:
                    assert r > 100 and g < 0.4 * r and b < 0.4 * r, (log.name, i, rgb)
                    seen["red"] += 1
                else:
                    assert g > 100 and r < 0.5 * g and b < 0.7 * g, (log.name, i, rgb)
                    seen["green"] += 1
    assert seen["red"] >= 5 and seen["green"] >= 3 and seen["obstacle"] >= 5, seen


def test_stop_go_profile_is_continuous_and_consistent():
    """The speed profile's distance is the integral of its speed, and its speed the integral of its
    acceleration; speed and acceleration are continuous at every joint (trapezoid over 1 ms steps: the error
    is ~ dt^2 max|jerk| * duration, far below the 1e-3 bounds)."""
    road_s = np.arange(0.0, 800.0, 0.25)
    path = demo_events.EgoPath.build(road_s, np.zeros_like(road_s), np.zeros_like(road_s),
                                     demo_events.LaneOffset(-1.8))
    gates = [demo_events.Gate(1, 150.0, True, 2.0, 1.5, 2.0), demo_events.Gate(2, 300.0, False, 2.0, 1.5, 2.0),
             demo_events.Gate(3, 420.0, True, 1.7, 1.3, 1.0)]
    profile = demo_events.schedule_stops(gates, path, 80.0, 9.0)
    t = np.arange(0.0, 60.0, 1e-3)
    v = np.array([profile.v(x) for x in t])
    a = np.array([profile.dv(x) for x in t])
    d = np.array([profile.dist(x) for x in t])
    integral_v = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * 1e-3)])
    integral_a = 9.0 + np.concatenate([[0.0], np.cumsum(0.5 * (a[1:] + a[:-1]) * 1e-3)])
    assert np.abs(d - integral_v).max() < 1e-3 and np.abs(v - integral_a).max() < 1e-3
    assert np.abs(np.diff(v)).max() < 3e-3 and np.abs(np.diff(a)).max() < 1e-2  # no jumps at the joints
    assert v.min() >= 0.0 and gates[0].t_green > 0 and gates[2].t_green > gates[0].t_green
    assert not np.isfinite(gates[1].t_green)  # green all along
    rest = v < 1e-9
    stops = np.unique(np.round(d[rest], 6))
    np.testing.assert_allclose(stops, [150.0 - 80.0 - demo_events.STOP_BACK_M, 420.0 - 80.0 - demo_events.STOP_BACK_M])


def test_lane_offset_step_has_continuous_curvature():
    step = demo_events.LaneOffset(-1.8, ((100.0, 140.0, 3.6),))
    s = np.linspace(90.0, 150.0, 60001)
    o, slope = step.value(s), step.slope(s)
    np.testing.assert_allclose(o[[0, -1]], [-1.8, 1.8])
    np.testing.assert_allclose(np.gradient(o, s), slope, atol=1e-6)
    curvature = np.gradient(slope, s)
    assert np.abs(curvature[[0, -1]]).max() < 1e-6 and np.abs(np.diff(curvature)).max() < 1e-5
