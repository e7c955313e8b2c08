"""Preprocessing geometry on real pixels, extrinsics, SE(2) and quaternion math."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cache.errors import CachePreprocessError
from cache.preprocess import PreprocessConfig, adjust_intrinsics, crop_offsets, preprocess_image
from demoworld.rig import navsim_like_rig
from navsim_io.images import load_image
from wamcore.config import ConfigError, from_dict
from wamcore.rigid import (
    absolute_to_relative_se2,
    cam2ego_matrix,
    ego2cam_matrix,
    project_points,
    quaternion_from_yaw_pitch_roll,
    quaternion_to_rotation,
    quaternion_yaw,
    relative_cam2world,
    relative_to_absolute_se2,
    wrap_angle,
)

# ---------------------------------------------------------------------------------------------------
# The dot test: project 3-D points with (K, T), render them into a full-size image, run the project's
# own read + resize + crop path, find the dots in the crop and compare with the projection by (K', T).

_SIGMA_PX = 5.0  # dot size in source pixels


def _render_dots(uv: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Gaussian dots centred at continuous (corner-convention) positions uv, as a (H, W, 3) uint8 image."""
    h, w = hw
    img = np.zeros((h, w), np.float64)
    r = int(4 * _SIGMA_PX)
    for u, v in uv:
        i0, j0 = int(u) - r, int(v) - r
        ii = np.arange(i0, i0 + 2 * r + 1) + 0.5  # pixel centres
        jj = np.arange(j0, j0 + 2 * r + 1) + 0.5
        g = np.exp(-((jj[:, None] - v) ** 2 + (ii[None, :] - u) ** 2) / (2 * _SIGMA_PX**2))
        img[j0 : j0 + 2 * r + 1, i0 : i0 + 2 * r + 1] += 250.0 * g
    grey = np.clip(np.round(img), 0, 255).astype(np.uint8)
    return np.stack([grey, grey // 2, grey], axis=-1)  # coloured, so a channel mix-up would still be found


def _find_dots(img: np.ndarray) -> np.ndarray:
    """Intensity-weighted centroids (corner convention) of the bright blobs of a crop."""
    lum = img[..., 0].astype(np.float64)
    n, labels, stats, _ = cv2.connectedComponentsWithStats((lum > 12).astype(np.uint8), connectivity=8)
    out = []
    for k in range(1, n):
        x, y, bw, bh = stats[k, :4]
        x0, y0 = max(0, x - 2), max(0, y - 2)
        patch = lum[y0 : y + bh + 2, x0 : x + bw + 2]
        jj, ii = np.mgrid[y0 : y0 + patch.shape[0], x0 : x0 + patch.shape[1]]
        m = patch.sum()
        out.append([((ii + 0.5) * patch).sum() / m, ((jj + 0.5) * patch).sum() / m])
    return np.array(out)


def _dot_case(cfg: PreprocessConfig, camera: str, tmp_path, seed: int = 0):
    rng = np.random.default_rng(seed)
    cam = navsim_like_rig(cfg.source_hw[::-1])[camera]  # the rig takes (W, H)
    k, t_ego2cam = cam.intrinsic, ego2cam_matrix(cam.sensor2lidar_rotation, cam.sensor2lidar_translation)
    sx, sy = cfg.scale
    ox, oy = crop_offsets(cfg)
    ch, cw = cfg.crop_hw
    # Source-pixel region that lands inside the crop with a margin, on a jittered grid of dots.
    margin = 6
    u_lo, u_hi = (ox + margin) / sx, (ox + cw - margin) / sx
    v_lo, v_hi = (oy + margin) / sy, (oy + ch - margin) / sy
    spacing = max(16 / min(sx, sy), 10 * _SIGMA_PX)  # >= 16 px apart in the crop, blobs never touch
    us = np.arange(u_lo + spacing / 2, u_hi - spacing / 2, spacing)
    vs = np.arange(v_lo + spacing / 2, v_hi - spacing / 2, spacing)
    uv0 = np.stack(np.meshgrid(us, vs), -1).reshape(-1, 2) + rng.uniform(-0.2, 0.2, (len(us) * len(vs), 2)) * spacing
    # Back-project to 3-D ego-frame points at random depths: these are the points of the test.
    depth = rng.uniform(3.0, 80.0, len(uv0))
    p_cam = (np.linalg.inv(k) @ np.concatenate([uv0, np.ones((len(uv0), 1))], 1).T).T * depth[:, None]
    points_ego = p_cam @ cam.sensor2lidar_rotation.T + cam.sensor2lidar_translation

    uv_full, z = project_points(k, t_ego2cam, points_ego)
    assert (z > 0).all()
    path = tmp_path / "dots.png"
    assert cv2.imwrite(str(path), cv2.cvtColor(_render_dots(uv_full, cfg.source_hw), cv2.COLOR_RGB2BGR))
    crop = preprocess_image(load_image(tmp_path, "dots.png", expected_hw=cfg.source_hw), cfg)
    assert crop.shape == (ch, cw, 3) and crop.dtype == np.uint8

    expected, _ = project_points(adjust_intrinsics(k, cfg), t_ego2cam, points_ego)
    found = _find_dots(crop)
    assert len(found) == len(expected), "every dot is found once, no dot merges or vanishes"
    dist = np.linalg.norm(found[:, None, :] - expected[None, :, :], axis=-1)
    match = dist.argmin(axis=0)
    assert len(set(match.tolist())) == len(expected)
    err = found[match] - expected  # (N, 2)
    return err, k, points_ego, t_ego2cam, found[match]


@pytest.mark.parametrize(
    "cfg, camera",
    [
        (PreprocessConfig(), "CAM_L0"),  # the paper's 1920x1080 -> 455x256 -> 448x224
        (PreprocessConfig(), "CAM_F0"),
        (PreprocessConfig(source_hw=(900, 1600), resize_hw=(291, 517), crop_hw=(280, 500)), "CAM_R0"),
        (PreprocessConfig(resize_hw=(720, 1280), crop_hw=(700, 1200), interpolation="linear"), "CAM_F0"),
    ],
)
def test_dots_land_where_adjusted_intrinsics_project_them(cfg, camera, tmp_path):
    err, *_ = _dot_case(cfg, camera, tmp_path)
    assert np.abs(err).max() < 0.5, f"max error {np.abs(err).max():.3f} px"
    assert np.abs(err.mean(axis=0)).max() < 0.1, f"bias {err.mean(axis=0)} px"


@pytest.mark.slow
def test_pil_bicubic_crops_are_the_releases_image_processor_output(tmp_path):
    """``interpolation: pil_bicubic``: the crop of a raw 1920x1080 frame is, pixel for pixel, Pillow's bicubic
    resize to 455x256 then the centre crop at (3, 16), which is what the Hugging Face DINOv2 processor of the
    public release makes of the frame; and the dots still land where K' projects them."""
    from PIL import Image

    cfg = PreprocessConfig(interpolation="pil_bicubic")
    img = np.random.default_rng(3).integers(0, 256, (1080, 1920, 3), dtype=np.uint8)
    ref = np.asarray(Image.fromarray(img).resize((455, 256), Image.BICUBIC))[16:240, 3:451]
    np.testing.assert_array_equal(preprocess_image(img, cfg), ref)
    assert not np.array_equal(preprocess_image(img, PreprocessConfig()), ref)  # area is another filter
    err, *_ = _dot_case(cfg, "CAM_F0", tmp_path)
    assert np.abs(err).max() < 0.5 and np.abs(err.mean(axis=0)).max() < 0.1, err


def test_dot_test_detects_half_pixel_offset_error(tmp_path):
    """Subtracting the paper's literal Delta_x = 3.5 instead of the 3 px actually cut is visibly wrong."""
    cfg = PreprocessConfig()
    _, k, points, t, found = _dot_case(cfg, "CAM_L0", tmp_path)
    sx, sy = cfg.scale
    k_literal = np.array([[k[0, 0] * sx, 0, k[0, 2] * sx - 3.5], [0, k[1, 1] * sy, k[1, 2] * sy - 16.0], [0, 0, 1]])
    uv_literal, _ = project_points(k_literal, t, points)
    assert np.mean(found[:, 0] - uv_literal[:, 0]) > 0.4  # the dots sit half a pixel right of that K'


def test_paper_numbers():
    cfg = PreprocessConfig()
    assert crop_offsets(cfg) == (3, 16)
    k = np.array([[1545.0, 0.0, 960.0], [0.0, 1545.0, 560.0], [0.0, 0.0, 1.0]])
    kp = adjust_intrinsics(k, cfg)
    np.testing.assert_allclose(
        kp,
        [[1545 * 455 / 1920, 0, 960 * 455 / 1920 - 3], [0, 1545 * 256 / 1080, 560 * 256 / 1080 - 16], [0, 0, 1]],
        rtol=0, atol=1e-12,
    )
    # Batched K works the same.
    np.testing.assert_allclose(adjust_intrinsics(np.stack([k, 2 * k]), cfg)[0], kp)
    img = np.random.default_rng(0).integers(0, 255, (1080, 1920, 3), dtype=np.uint8)
    out = preprocess_image(img, cfg)
    assert out.shape == (224, 448, 3) and out.flags["C_CONTIGUOUS"]
    resized = cv2.resize(img, (455, 256), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(out, resized[16:240, 3:451])


def test_preprocess_config_validation():
    with pytest.raises(ConfigError, match="crop_hw"):
        PreprocessConfig(crop_hw=(224, 460))
    with pytest.raises(ConfigError, match="crop_hw"):
        PreprocessConfig(resize_hw=(200, 455))
    with pytest.raises(ConfigError, match="interpolation"):
        PreprocessConfig(interpolation="cubic")
    with pytest.raises(ConfigError, match="source_hw"):
        PreprocessConfig(source_hw=(0, 1920))


def test_preprocess_config_loads_from_yaml_data():
    # Loads from YAML-style data through the project's strict config loader (lists become (H, W) tuples).
    cfg = from_dict(PreprocessConfig, {"source_hw": [270, 480], "crop_hw": [224, 448]})
    assert cfg.source_hw == (270, 480) and cfg.resize_hw == (256, 455)
    with pytest.raises(ConfigError, match="crop_hw"):
        from_dict(PreprocessConfig, {"crop_hw": [224, 500]})


def test_preprocess_rejects_wrong_image_size():
    with pytest.raises(CachePreprocessError, match="source size"):
        preprocess_image(np.zeros((270, 480, 3), np.uint8), PreprocessConfig())
    with pytest.raises(CachePreprocessError, match="uint8"):
        preprocess_image(np.zeros((1080, 1920, 3), np.float32), PreprocessConfig())


# ---------------------------------------------------------------------------------------------------
# Extrinsics

_angles = st.floats(-math.pi, math.pi, allow_nan=False)
_coords = st.floats(-50.0, 50.0, allow_nan=False)


def _random_rotation(a: float, b: float, c: float) -> np.ndarray:
    return quaternion_to_rotation(quaternion_from_yaw_pitch_roll(a, b / 2, c))


@settings(max_examples=50, deadline=None)
@given(_angles, _angles, _angles, _coords, _coords, _coords)
def test_ego2cam_is_the_inverse_of_cam2ego(a, b, c, x, y, z):
    r, t = _random_rotation(a, b, c), np.array([x, y, z])
    c2e, e2c = cam2ego_matrix(r, t), ego2cam_matrix(r, t)
    np.testing.assert_allclose(c2e @ e2c, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(e2c, np.linalg.inv(c2e), atol=1e-9)
    p_cam = np.array([1.0, -2.0, 7.0])
    np.testing.assert_allclose(c2e[:3, :3] @ p_cam + c2e[:3, 3], r @ p_cam + t)  # NAVSIM: p_ego = R p_cam + t


def test_relative_cam2world_maps_camera_i_points_into_view_0():
    rig = navsim_like_rig()
    names = ["CAM_L0", "CAM_F0", "CAM_R0"]
    c2e = np.stack([cam2ego_matrix(rig[n].sensor2lidar_rotation, rig[n].sensor2lidar_translation) for n in names])
    rel = relative_cam2world(c2e)  # (3, 4, 4)
    np.testing.assert_allclose(rel[0], np.eye(4), atol=1e-12)
    p_ego = np.array([12.0, 3.0, 0.5, 1.0])
    p_cams = [ego2cam_matrix(rig[n].sensor2lidar_rotation, rig[n].sensor2lidar_translation) @ p_ego for n in names]
    for i in range(3):
        np.testing.assert_allclose(rel[i] @ p_cams[i], p_cams[0], atol=1e-9)
    # OpenCV axes: the front camera's optical axis (z) is +55 deg of yaw to the right of L0's.
    z_f0_in_l0 = rel[1][:3, 2]
    assert z_f0_in_l0[0] > 0.7  # points to L0's right (x right)


# ---------------------------------------------------------------------------------------------------
# SE(2) and angles

_big = st.floats(-1e6, 1e6, allow_nan=False)
_any_angle = st.floats(-50.0, 50.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(_big, _big, _any_angle), min_size=1, max_size=6), st.tuples(_big, _big, _any_angle))
def test_se2_global_local_global_identity(poses, origin):
    poses, origin = np.array(poses), np.array(origin)
    local = absolute_to_relative_se2(poses, origin)
    back = relative_to_absolute_se2(local, origin)
    np.testing.assert_allclose(back[:, :2], poses[:, :2], atol=1e-6, rtol=0)
    dtheta = wrap_angle(back[:, 2] - poses[:, 2])
    np.testing.assert_allclose(dtheta, 0.0, atol=1e-9)
    assert np.all(np.abs(local[:, 2]) <= math.pi)


@settings(max_examples=100, deadline=None)
@given(st.tuples(_coords, _coords, _any_angle), st.tuples(_coords, _coords, _any_angle))
def test_se2_matches_homogeneous_matrices(pose, origin):
    def mat(x, y, t):
        return np.array([[math.cos(t), -math.sin(t), x], [math.sin(t), math.cos(t), y], [0, 0, 1]])

    rel = np.linalg.inv(mat(*origin)) @ mat(*pose)
    local = absolute_to_relative_se2(np.array([pose]), np.array(origin))[0]
    np.testing.assert_allclose(local[:2], rel[:2, 2], atol=1e-9)
    assert abs(wrap_angle(local[2] - math.atan2(rel[1, 0], rel[0, 0]))) < 1e-9
    # x forward, y left: a point 1 m ahead of a north-facing origin has local (1, 0).
    np.testing.assert_allclose(absolute_to_relative_se2(np.array([[0.0, 1.0, 0.0]]),
                                                        np.array([0.0, 0.0, math.pi / 2]))[0],
                               [1.0, 0.0, -math.pi / 2], atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_angle(a):
    w = float(wrap_angle(a))
    assert -math.pi <= w <= math.pi
    k = (a - w) / (2 * math.pi)
    assert abs(k - round(k)) < 1e-9 * max(1.0, abs(a))


# ---------------------------------------------------------------------------------------------------
# Quaternion yaw (pyquaternion's formula)


def _matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """Independent rotation matrix -> [w, x, y, z] (Shepperd's method)."""
    tr = np.trace(r)
    if tr > 0:
        s = 2 * math.sqrt(1 + tr)
        return np.array([s / 4, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    i = int(np.argmax(np.diag(r)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2 * math.sqrt(1 + r[i, i] - r[j, j] - r[k, k])
    q = np.zeros(4)
    q[0] = (r[k, j] - r[j, k]) / s
    q[1 + i] = s / 4
    q[1 + j] = (r[j, i] + r[i, j]) / s
    q[1 + k] = (r[k, i] + r[i, k]) / s
    return q


def _rx(a):
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def _ry(a):
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _rz(a):
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


@settings(max_examples=200, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(0.2, 5.0))
def test_quaternion_yaw_is_pyquaternions(yaw, pitch, roll, scale):
    # pyquaternion documents yaw_pitch_roll as the angles of R = R_x(roll) R_y(pitch) R_z(yaw).
    r = _rx(roll) @ _ry(pitch) @ _rz(yaw)
    q = _matrix_to_quaternion(r)
    assert abs(wrap_angle(quaternion_yaw(q * scale) - yaw)) < 1e-9  # normalised first, like pyquaternion
    assert abs(wrap_angle(quaternion_yaw(quaternion_from_yaw_pitch_roll(yaw, pitch, roll)) - yaw)) < 1e-12
    np.testing.assert_allclose(quaternion_to_rotation(quaternion_from_yaw_pitch_roll(yaw, pitch, roll)), r, atol=1e-12)


def test_quaternion_yaw_differs_from_textbook_formula():
    q = quaternion_from_yaw_pitch_roll(0.7, 0.05, 0.04)
    w, x, y, z = q
    textbook = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    assert abs(quaternion_yaw(q) - 0.7) < 1e-12
    assert abs(textbook - 0.7) > 1e-3
