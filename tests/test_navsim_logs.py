"""The NAVSIM/OpenScene log reader: round trip of the synthetic world and every typed error."""

from __future__ import annotations

import copy
import math
import pickle

import cv2
import numpy as np
import pytest

from cache.sample import CAMERAS
from navsim_io.errors import DataRootError, FrameError, ImageError, LogReadError, NavsimInputError
from navsim_io.images import load_image
from navsim_io.logs import (
    ALL_CAMERAS,
    load_log,
    logs_dir,
    parse_frame,
    read_log,
    resolve_data_root,
    sensor_root,
)
from pipeline.errors import PipelineError, SplitError
from wamcore.rigid import absolute_to_relative_se2, quaternion_to_rotation, wrap_angle


def _log_path(ds, name=None):
    return ds.logs_dir / f"{name or ds.train_logs[0]}.pkl"


# ---------------------------------------------------------------------------------------------------
# Round trip


def test_reader_round_trips_the_synthetic_world(demo_dataset):
    ds = demo_dataset
    assert sorted(p.stem for p in ds.logs_dir.glob("*.pkl")) == sorted(ds.logs)
    for name, truth in ds.logs.items():
        frames = read_log(_log_path(ds, name), cameras=ALL_CAMERAS)
        assert [f.token for f in frames] == truth.tokens
        assert all(f.log_name == name for f in frames)
        np.testing.assert_array_equal([f.timestamp for f in frames], truth.timestamps)
        poses = np.stack([f.pose for f in frames])
        assert poses.dtype == np.float64
        np.testing.assert_array_equal(poses[:, :2], truth.poses[:, :2])
        np.testing.assert_allclose(wrap_angle(poses[:, 2] - truth.poses[:, 2]), 0.0, atol=1e-12)
        np.testing.assert_allclose(np.stack([f.velocity for f in frames]), truth.velocity, atol=1e-12)
        np.testing.assert_allclose(np.stack([f.acceleration for f in frames]), truth.acceleration, atol=1e-12)
        np.testing.assert_array_equal([f.command for f in frames], truth.commands)
        for f in frames:
            assert f.has_route and len(f.roadblock_ids) > 0
            assert list(f.cameras) == list(ALL_CAMERAS)
            expected_status = np.concatenate([np.eye(4)[f.command], f.velocity, f.acceleration]).astype(np.float32)
            assert f.ego_status.dtype == np.float32 and f.ego_status.shape == (8,)
            np.testing.assert_array_equal(f.ego_status, expected_status)
        for i, f in enumerate(frames):
            for cam_name, cam in f.cameras.items():
                rig = ds.rig[cam_name]
                assert cam.name == cam_name
                assert cam.data_path == truth.data_paths[cam_name][i]
                np.testing.assert_array_equal(cam.intrinsic, rig.intrinsic)
                np.testing.assert_array_equal(cam.sensor2lidar_rotation, rig.sensor2lidar_rotation)
                np.testing.assert_array_equal(cam.sensor2lidar_translation, rig.sensor2lidar_translation)
                np.testing.assert_array_equal(cam.distortion, rig.distortion)
    # Commands: every one of left / forward / right occurs in the demo world.
    all_commands = np.concatenate([t.commands for t in ds.logs.values()])
    assert set(all_commands.tolist()) == {0, 1, 2}


def test_default_cameras_are_left_front_right_in_order(demo_dataset):
    assert CAMERAS == ("CAM_L0", "CAM_F0", "CAM_R0")
    frames = read_log(_log_path(demo_dataset))
    assert list(frames[0].cameras) == ["CAM_L0", "CAM_F0", "CAM_R0"]


def test_yaw_uses_pyquaternion_formula_on_pitched_and_rolled_frames(demo_dataset):
    """The demo's quaternions carry pitch and roll, so the textbook yaw would be measurably off."""
    raw = load_log(_log_path(demo_dataset))
    truth = demo_dataset.logs[demo_dataset.train_logs[0]]
    diffs = []
    for frame, true_heading in zip(raw, truth.poses[:, 2]):
        w, x, y, z = frame["ego2global_rotation"]
        textbook = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        diffs.append(abs(wrap_angle(textbook - true_heading)))
        np.testing.assert_allclose(quaternion_to_rotation(frame["ego2global_rotation"]), frame["ego2global"][:3, :3],
                                   atol=1e-12)
    assert max(diffs) > 1e-6
    pitch_roll = np.abs(truth.pitch_roll)
    assert pitch_roll.max() < 0.05 and pitch_roll.max() > 1e-3


def test_ego_dynamic_state_is_consistent_with_the_poses(demo_dataset):
    for truth in demo_dataset.logs.values():
        frames = read_log(_log_path(demo_dataset, truth.name))
        poses = np.stack([f.pose for f in frames])
        for i in range(1, len(frames) - 1):
            # Central difference of the global positions, in frame i's ego frame (x forward, y left).
            local = absolute_to_relative_se2(poses[[i - 1, i + 1]], poses[i])
            v_fd = (local[1, :2] - local[0, :2]) / 1.0
            np.testing.assert_allclose(v_fd, frames[i].velocity, atol=0.2)
            # Centripetal a_y = v * yaw rate: the heading change over the two intervals is the integral of the
            # yaw rate a_y / v, by Simpson's rule over frames i-1, i, i+1 (error ~ h^5 max|d4 yaw rate|, far
            # below 0.02 rad for paths whose curvature changes over tens of metres; lane changes on curves
            # make the plain central difference too coarse for a fixed a_y tolerance).
            rate = [frames[k].acceleration[1] / frames[k].velocity[0] if frames[k].velocity[0] > 0.1 else 0.0
                    for k in (i - 1, i, i + 1)]
            turned = wrap_angle(poses[i + 1, 2] - poses[i - 1, 2])
            assert abs(turned - 0.5 / 3 * (rate[0] + 4 * rate[1] + rate[2])) < 0.02, (truth.name, i)


def test_driving_command_follows_the_route_20m_ahead(demo_dataset):
    """Independent restatement: the ego drives on its route's lane, so the route point 20 m ahead is where the ego
    is after 20 m of its own future path; its lateral offset (+-2 m) gives left / forward / right. Frames with a
    lane change (around an obstacle) within that path are left out: a lane change is not a route change."""
    checked = 0
    for truth in demo_dataset.logs.values():
        frames = read_log(_log_path(demo_dataset, truth.name))
        xy = np.stack([f.pose[:2] for f in frames])
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        for i, f in enumerate(frames):
            if arc[-1] - arc[i] < 21.0:
                break
            ahead = np.flatnonzero(arc <= arc[i] + 25.0)  # the frames on the next 20 m (and a little more)
            window = truth.lane_offset[i:ahead[-1] + 2]
            if np.abs(window - truth.lane_offset[i]).max() > 0.01:
                continue
            target = arc[i] + 20.0
            p = np.array([np.interp(target, arc, xy[:, 0]), np.interp(target, arc, xy[:, 1])])
            lateral = absolute_to_relative_se2(np.array([[p[0], p[1], 0.0]]), f.pose)[0, 1]
            if abs(abs(lateral) - 2.0) < 0.3:
                continue  # chord vs. arc interpolation error near the threshold
            expected = 0 if lateral >= 2.0 else 2 if lateral <= -2.0 else 1
            assert f.command == expected, (truth.name, i, lateral)
            checked += 1
    assert checked > 20


def test_raw_frames_carry_navsim_keys(demo_dataset):
    raw = load_log(_log_path(demo_dataset))
    keys = {
        "token", "frame_idx", "timestamp", "log_name", "log_token", "scene_name", "scene_token", "map_location",
        "roadblock_ids", "vehicle_name", "can_bus", "lidar_path", "lidar2ego_translation", "lidar2ego_rotation",
        "ego2global_translation", "ego2global_rotation", "ego_dynamic_state", "traffic_lights", "driving_command",
        "cams", "sample_prev", "sample_next", "ego2global", "lidar2ego", "lidar2global", "anns",
    }
    for frame in raw:
        assert keys <= set(frame)
        assert set(frame["cams"]) == set(ALL_CAMERAS)
        for cam in frame["cams"].values():
            assert set(cam) == {"data_path", "sensor2lidar_rotation", "sensor2lidar_translation", "cam_intrinsic",
                                "distortion"}
        assert len(frame["token"]) == 16 and int(frame["token"], 16) >= 0
        assert frame["log_name"] == demo_dataset.train_logs[0]
        assert isinstance(frame["timestamp"], int)
        anns = frame["anns"]
        n = len(anns["gt_boxes"])
        assert anns["gt_boxes"].shape == (n, 7) and len(anns["gt_names"]) == n == len(anns["track_tokens"])
    assert np.all(np.diff([f["timestamp"] for f in raw]) == 500_000)


# ---------------------------------------------------------------------------------------------------
# Paths


def test_data_root_resolution(demo_dataset, monkeypatch, tmp_path):
    monkeypatch.delenv("OPENSCENE_DATA_ROOT", raising=False)
    with pytest.raises(DataRootError, match="OPENSCENE_DATA_ROOT"):
        resolve_data_root(None)
    with pytest.raises(DataRootError, match=str(tmp_path / "missing")):
        resolve_data_root(tmp_path / "missing")
    monkeypatch.setenv("OPENSCENE_DATA_ROOT", str(demo_dataset.root))
    assert resolve_data_root(None) == demo_dataset.root
    assert resolve_data_root(str(demo_dataset.root)) == demo_dataset.root
    assert logs_dir(demo_dataset.root, "demo") == demo_dataset.root / "navsim_logs" / "demo"
    assert sensor_root(demo_dataset.root, "demo") == demo_dataset.root / "sensor_blobs" / "demo"
    with pytest.raises(DataRootError, match=r"trainval.*\['demo'\]"):
        logs_dir(demo_dataset.root, "trainval")
    with pytest.raises(DataRootError, match="trainval"):
        sensor_root(demo_dataset.root, "trainval")


# ---------------------------------------------------------------------------------------------------
# Typed errors


def test_unreadable_pickles(demo_dataset, tmp_path):
    data = _log_path(demo_dataset).read_bytes()
    truncated = tmp_path / "truncated.pkl"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogReadError, match=r"truncated\.pkl.*truncated") as info:
        load_log(truncated)
    assert info.value.path == str(truncated)
    garbage = tmp_path / "garbage.pkl"
    garbage.write_bytes(b"this is not a pickle at all")
    with pytest.raises(LogReadError, match="garbage.pkl"):
        load_log(garbage)
    not_list = tmp_path / "dict.pkl"
    not_list.write_bytes(pickle.dumps({"token": "x"}))
    with pytest.raises(LogReadError, match="expected a list"):
        load_log(not_list)
    with pytest.raises(LogReadError, match="not found"):
        load_log(tmp_path / "absent.pkl")


@pytest.fixture
def raw_frame(demo_dataset):
    frame = load_log(_log_path(demo_dataset))[5]
    return copy.deepcopy(frame)


def _parse(frame, ds, **kw):
    return parse_frame(frame, log_path=_log_path(ds), **kw)


def test_frame_without_configured_camera(raw_frame, demo_dataset):
    del raw_frame["cams"]["CAM_L0"]
    _parse(raw_frame, demo_dataset, cameras=("CAM_F0",))  # not configured: fine
    with pytest.raises(FrameError) as info:
        _parse(raw_frame, demo_dataset)
    msg = str(info.value)
    assert raw_frame["token"] in msg and "CAM_L0" in msg and _log_path(demo_dataset).name in msg
    assert info.value.camera == "CAM_L0" and info.value.token == raw_frame["token"]


def test_non_finite_pose(raw_frame, demo_dataset):
    bad = copy.deepcopy(raw_frame)
    bad["ego2global_translation"] = np.array([np.nan, 1.0, 2.0])
    with pytest.raises(FrameError, match=rf"{raw_frame['token']}.*non-finite pose"):
        _parse(bad, demo_dataset)
    bad = copy.deepcopy(raw_frame)
    bad["ego2global_rotation"] = np.array([1.0, 0.0, np.inf, 0.0])
    with pytest.raises(FrameError, match="non-finite pose"):
        _parse(bad, demo_dataset)
    bad = copy.deepcopy(raw_frame)
    bad["ego_dynamic_state"] = [1.0, float("nan"), 0.0, 0.0]
    with pytest.raises(FrameError, match="non-finite ego_dynamic_state"):
        _parse(bad, demo_dataset)


def test_bad_calibration(raw_frame, demo_dataset):
    bad = copy.deepcopy(raw_frame)
    bad["cams"]["CAM_F0"]["cam_intrinsic"] = np.eye(4)
    with pytest.raises(FrameError, match=r"CAM_F0.*shape \(3, 3\), got \(4, 4\)") as info:
        _parse(bad, demo_dataset)
    assert raw_frame["token"] in str(info.value) and info.value.camera == "CAM_F0"
    bad = copy.deepcopy(raw_frame)
    bad["cams"]["CAM_R0"]["sensor2lidar_rotation"][0, 0] = np.nan
    with pytest.raises(FrameError, match="CAM_R0.*non-finite sensor2lidar_rotation"):
        _parse(bad, demo_dataset)
    bad = copy.deepcopy(raw_frame)
    bad["cams"]["CAM_R0"]["sensor2lidar_translation"] = np.array([0.0, np.inf, 1.0])
    with pytest.raises(FrameError, match="CAM_R0.*non-finite sensor2lidar_translation"):
        _parse(bad, demo_dataset)
    bad = copy.deepcopy(raw_frame)
    bad["cams"]["CAM_L0"]["sensor2lidar_rotation"] = 2 * np.eye(3)
    with pytest.raises(FrameError, match="CAM_L0.*not a rotation"):
        _parse(bad, demo_dataset)
    # the tolerances: R^T R within 1e-4 of I (float32 calibrations pass), K's last row (0, 0, 1) to 1e-5 relative
    rot = np.asarray(raw_frame["cams"]["CAM_L0"]["sensor2lidar_rotation"], np.float64)
    for r, ok in ((rot * (1 + 2e-5), True), (rot * (1 + 1e-3), False), (rot @ np.diag([1.0, 1.0, -1.0]), False)):
        bad = copy.deepcopy(raw_frame)
        bad["cams"]["CAM_L0"]["sensor2lidar_rotation"] = r
        if ok:
            _parse(bad, demo_dataset)
        else:
            with pytest.raises(FrameError, match="CAM_L0.*not a rotation"):
                _parse(bad, demo_dataset)
    k = np.asarray(raw_frame["cams"]["CAM_F0"]["cam_intrinsic"], np.float64)
    for last, ok in (((0.0, 0.0, 1.0 + 1e-6), True), ((0.0, 1e-3, 1.0), False), ((0.0, 0.0, 2.0), False)):
        bad = copy.deepcopy(raw_frame)
        bad["cams"]["CAM_F0"]["cam_intrinsic"] = np.vstack([k[:2], last])
        if ok:
            _parse(bad, demo_dataset)
        else:
            with pytest.raises(FrameError, match="CAM_F0.*not a pinhole"):
                _parse(bad, demo_dataset)


def test_bad_command_and_missing_keys(raw_frame, demo_dataset):
    bad = copy.deepcopy(raw_frame)
    bad["driving_command"] = np.array([1, 1, 0, 0])
    with pytest.raises(FrameError, match="one-hot"):
        _parse(bad, demo_dataset)
    bad = copy.deepcopy(raw_frame)
    del bad["ego_dynamic_state"]
    with pytest.raises(FrameError, match="ego_dynamic_state"):
        _parse(bad, demo_dataset)
    bad = copy.deepcopy(raw_frame)
    del bad["token"]
    with pytest.raises(FrameError, match="frame 5: missing or invalid 'token'"):
        _parse(bad, demo_dataset, index=5)


def test_images_load_as_rgb_and_bad_images_are_named(demo_dataset, tmp_path):
    frame = read_log(_log_path(demo_dataset))[0]
    sensors = sensor_root(demo_dataset.root, demo_dataset.data_split)
    img = load_image(sensors, frame.cameras["CAM_F0"].data_path, token=frame.token, expected_hw=(270, 480))
    assert img.shape == (270, 480, 3) and img.dtype == np.uint8
    # Channel order: a pure red PNG comes back as RGB (255, 0, 0), as NAVSIM's PIL loading gives.
    red_bgr = np.zeros((8, 8, 3), np.uint8)
    red_bgr[..., 2] = 255
    cv2.imwrite(str(tmp_path / "red.png"), red_bgr)
    np.testing.assert_array_equal(load_image(tmp_path, "red.png")[0, 0], [255, 0, 0])

    with pytest.raises(ImageError, match=rf"nope\.jpg.*{frame.token}.*not found") as info:
        load_image(sensors, "nope.jpg", token=frame.token)
    assert info.value.token == frame.token
    src = sensors / frame.cameras["CAM_F0"].data_path
    data = src.read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageError, match=r"cut\.jpg.*truncated"):
        load_image(tmp_path, "cut.jpg", token=frame.token)
    (tmp_path / "junk.jpg").write_bytes(b"\x00garbage" * 100)
    with pytest.raises(ImageError, match=r"junk\.jpg.*cannot decode"):
        load_image(tmp_path, "junk.jpg")
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(ImageError, match="cannot decode"):
        load_image(tmp_path, "empty.jpg")
    with pytest.raises(ImageError, match="expected a 1920x1080 image, got 480x270"):
        load_image(sensors, frame.cameras["CAM_F0"].data_path, expected_hw=(1080, 1920))


def test_error_types_are_distinguishable():
    kinds = [DataRootError, SplitError, LogReadError, FrameError, ImageError]
    for kind in kinds:  # the NAVSIM input's errors and the pipeline's own, each under its root
        assert (issubclass(kind, PipelineError if kind is SplitError else NavsimInputError)
                and issubclass(kind, ValueError))
    for a in kinds:
        for b in kinds:
            assert (a is b) == issubclass(a, b)
    err = FrameError("bad K", path="x.pkl", token="abc", camera="CAM_F0")
    assert str(err) == "x.pkl, token abc: camera CAM_F0: bad K"
    assert (err.path, err.token, err.camera) == ("x.pkl", "abc", "CAM_F0")

