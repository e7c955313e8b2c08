"""The synthetic NAVSIM-format world: layout, determinism, rendered geometry and the demo-data command."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from demoworld.dataset import write_demo_dataset
from demoworld.errors import DemoDataError
from navsim_io.images import load_image
from navsim_io.logs import ALL_CAMERAS, load_log, read_log
from pipeline.cli import main
from pipeline.splits import SampleConfig, build_sample, resolve_split
from wamcore.rigid import ego2cam_matrix, project_points, quaternion_to_rotation


def test_layout_and_split_files(demo_dataset):
    ds = demo_dataset
    assert json.loads((ds.root / "demo_world.json").read_text())["complete"] is True
    split = yaml.safe_load((ds.split_dir / f"{ds.train_split}.yaml").read_text())
    assert split == {"defaults": [{"scene_filter": ds.train_split}], "data_split": "demo"}
    sf = yaml.safe_load((ds.split_dir / "scene_filter" / f"{ds.test_split}.yaml").read_text())
    assert sf["_target_"] == "navsim.common.dataclasses.SceneFilter" and sf["log_names"] == ds.test_logs
    assert sorted(ds.train_logs + ds.test_logs) == sorted(ds.logs) and not set(ds.train_logs) & set(ds.test_logs)
    tokens = set()
    for name in ds.logs:
        raw = load_log(ds.logs_dir / f"{name}.pkl")
        for frame in raw:
            tokens.add(frame["token"])
            for cam in ALL_CAMERAS:
                rel = frame["cams"][cam]["data_path"]
                assert rel.startswith(f"{name}/{cam}/") and rel.endswith(".jpg")
                assert (ds.sensor_root / rel).is_file()
    assert len(tokens) == sum(len(t.tokens) for t in ds.logs.values())  # unique
    frame = read_log(ds.logs_dir / f"{ds.test_logs[0]}.pkl", cameras=ALL_CAMERAS)[0]
    for cam in frame.cameras.values():
        img = load_image(ds.sensor_root, cam.data_path, expected_hw=ds.image_size[::-1])
        assert img.std() > 10  # a rendered scene, not a blank image


def test_rig_is_navsim_like(demo_dataset):
    rig = demo_dataset.rig
    forward = {name: rig[name].sensor2lidar_rotation[:, 2] for name in ALL_CAMERAS}  # optical axis in ego frame
    yaw = {name: np.degrees(np.arctan2(v[1], v[0])) for name, v in forward.items()}
    assert abs(yaw["CAM_F0"]) < 1e-6
    assert abs(yaw["CAM_L0"] - 55) < 1e-6 and abs(yaw["CAM_R0"] + 55) < 1e-6
    assert abs(abs(yaw["CAM_B0"]) - 180) < 1e-6
    for cam in rig.values():
        assert -0.1 < cam.sensor2lidar_rotation[2, 2] < 0  # optical axis slightly down
        np.testing.assert_allclose(cam.sensor2lidar_rotation[:, 1] @ [0, 0, 1], -1, atol=1e-3)  # image y is down


def test_future_trajectory_is_visible_on_the_road(demo_dataset):
    """Project the target trajectory (ground points on the ego's lane) into CAM_F0 with the calibration the
    reader returns: the pixels there are asphalt. Proves images, poses and calibration agree."""
    ds = demo_dataset
    asphalt = np.array([78, 78, 82])
    checked = 0
    for name in ds.logs:
        raw = load_log(ds.logs_dir / f"{name}.pkl")
        frames = read_log(ds.logs_dir / f"{name}.pkl")
        for i in range(0, len(frames) - 8, 3):
            spec = build_sample(frames, i, SampleConfig())
            cam = frames[i].cameras["CAM_F0"]
            img = load_image(ds.sensor_root, cam.data_path)
            # Trajectory points are SE(2) on the ground plane of the world; in the pitched/rolled ego frame
            # their height follows from the full ego rotation.
            rot = quaternion_to_rotation(raw[i]["ego2global_rotation"])
            c, s = np.cos(frames[i].pose[2]), np.sin(frames[i].pose[2])
            ground = np.stack([c * spec.trajectory[:, 0] - s * spec.trajectory[:, 1],
                               s * spec.trajectory[:, 0] + c * spec.trajectory[:, 1], np.zeros(8)], axis=1)
            points_ego = ground @ rot  # = rot.T @ (p_world - p_ego)
            e2c = ego2cam_matrix(cam.sensor2lidar_rotation, cam.sensor2lidar_translation)
            uv, z = project_points(cam.intrinsic, e2c, points_ego)
            h, w = img.shape[:2]
            # Image rectangles (padded) of the annotated vehicles: they hide the road behind them.
            occluders = []
            for x, y, zc, ln, wd, ht, yaw in raw[i]["anns"]["gt_boxes"]:
                corners = np.array([[sx * ln / 2, sy * wd / 2, sz * ht / 2]
                                    for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
                rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
                cuv, cz = project_points(cam.intrinsic, e2c, corners @ rz.T + [x, y, zc])
                if (cz > 0).all():
                    occluders.append((cuv.min(0) - 3, cuv.max(0) + 3))
            # Lateral offset of each target pose from the centre line: a lane change crosses its dashes.
            offsets = ds.logs[name].lane_offset[i + 1:i + 9]
            for (u, v), depth, dist, offset in zip(uv, z, np.linalg.norm(ground, axis=1), offsets):
                if depth <= 0 or not (2 <= u < w - 2 and 2 <= v < h - 2) or dist > 30.0:
                    continue  # outside the image, or far enough that a roadside post could hide it
                if abs(offset) < 0.5:
                    continue  # on the dashed centre line (white paint), halfway through a lane change
                if any((lo <= (u, v)).all() and ((u, v) <= hi).all() for lo, hi in occluders):
                    continue  # on or next to a vehicle in the image (anti-aliased, JPEG-blurred edges)
                pixel = img[int(v), int(u)].astype(int)
                assert np.abs(pixel - asphalt).max() < 25, (name, i, u, v, pixel)
                checked += 1
    assert checked > 40


@pytest.mark.slow
def test_deterministic_and_independent_of_workers(tmp_path):
    kw = dict(num_logs=2, frames_per_log=14, seed=3, image_size=(160, 90), image_cameras=("CAM_F0", "CAM_B0"))
    a = write_demo_dataset(tmp_path / "a", workers=1, **kw)
    b = write_demo_dataset(tmp_path / "b", workers=2, **kw)
    files_a = sorted(p.relative_to(a.root) for p in a.root.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b.root) for p in b.root.rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) > 2 * 14 * 2
    for rel in files_a:
        assert (a.root / rel).read_bytes() == (b.root / rel).read_bytes(), rel
    c = write_demo_dataset(tmp_path / "c", **{**kw, "seed": 4})
    assert c.logs[next(iter(c.logs))].tokens != a.logs[next(iter(a.logs))].tokens
    # Re-writing over a demo dataset is allowed; a foreign non-empty folder is refused.
    write_demo_dataset(tmp_path / "a", **kw)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("precious")
    with pytest.raises(DemoDataError, match="not empty"):
        write_demo_dataset(tmp_path / "mine", **kw)
    assert (tmp_path / "mine" / "thesis.tex").read_text() == "precious"


def test_bad_arguments(tmp_path):
    with pytest.raises(DemoDataError, match="num_logs"):
        write_demo_dataset(tmp_path / "x", num_logs=1)
    with pytest.raises(DemoDataError, match="frames_per_log"):
        write_demo_dataset(tmp_path / "x", frames_per_log=10)
    with pytest.raises(DemoDataError, match="CAM_Z9"):
        write_demo_dataset(tmp_path / "x", image_cameras=["CAM_Z9"])


@pytest.mark.slow
def test_demo_data_command(tmp_path):
    out = tmp_path / "demo"
    runner = CliRunner()
    result = runner.invoke(
        main, ["demo-data", str(out), "--logs", "2", "--frames-per-log", "15", "--seed", "1",
               "--image-size", "96x54", "--workers", "1"],
    )
    assert result.exit_code == 0, result.output
    assert "OPENSCENE_DATA_ROOT=" in result.output and "NAVSIM_DEVKIT_ROOT=" in result.output
    data_split, f = resolve_split("demo_train", out / "navsim_devkit")
    assert data_split == "demo" and len(f.log_names) == 1
    frames = read_log(out / "navsim_logs" / "demo" / f"{f.log_names[0]}.pkl", cameras=ALL_CAMERAS)
    assert len(frames) == 15
    assert load_image(out / "sensor_blobs" / "demo", frames[0].cameras["CAM_R2"].data_path).shape == (54, 96, 3)

    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "file").write_text("x")
    result = runner.invoke(main, ["demo-data", str(tmp_path / "busy"), "--image-size", "96x54"])
    assert result.exit_code == 2 and "not empty" in result.output
    result = runner.invoke(main, ["demo-data", str(tmp_path / "other"), "--image-size", "big"])
    assert result.exit_code == 2 and "WxH" in result.output
