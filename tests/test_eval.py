"""Open-loop metrics and the constant-velocity baseline on trajectories whose errors are known by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from latentwam.evaluate import (
    EgoStatusAccumulator,
    constant_velocity_trajectory,
    metrics_by_command,
    trajectory_metrics,
)

T = 0.5 * np.arange(1, 9)  # pose times 0.5..4.0 s


def _status(vx, vy, command=1):
    s = np.zeros(8, np.float32)
    s[command] = 1
    s[4:6] = vx, vy
    return s


def _straight(speed):
    p = np.zeros((8, 3))
    p[:, 0] = speed * T
    return p


def test_constant_velocity_is_navsims_straight_line_at_current_speed():
    status = np.stack([_status(3.0, 4.0), _status(0.0, 0.0)])
    cv = constant_velocity_trajectory(status)
    assert cv.shape == (2, 8, 3)
    np.testing.assert_allclose(cv[0, :, 0], 5.0 * T)  # |(3, 4)| = 5 m/s along x
    np.testing.assert_allclose(cv[0, :, 1:], 0.0)  # no lateral motion, heading 0
    np.testing.assert_allclose(cv[1], 0.0)


def test_cv_baseline_numbers_on_known_trajectories():
    status = np.stack([_status(5.0, 0.0), _status(5.0, 0.0, command=0)])
    gt = np.stack([_straight(6.0), _straight(5.0)])
    gt[1, :, 1] = 2.0  # second sample: 2 m lateral offset at every pose, heading 0.1 rad off
    gt[1, :, 2] = 0.1
    m = trajectory_metrics(constant_velocity_trajectory(status), gt)
    # sample 0: error 1 m per second of horizon; sample 1: 2 m at every pose
    assert m["l2_1s"] == pytest.approx((1.0 + 2.0) / 2)
    assert m["l2_2s"] == pytest.approx((2.0 + 2.0) / 2)
    assert m["l2_3s"] == pytest.approx((3.0 + 2.0) / 2)
    assert m["l2_4s"] == pytest.approx((4.0 + 2.0) / 2)
    assert m["ade"] == pytest.approx((T.mean() + 2.0) / 2)
    assert m["fde"] == pytest.approx(m["l2_4s"])
    assert m["l2_avg_2s"] == pytest.approx((np.mean([0.5, 1.0, 1.5, 2.0]) + 2.0) / 2)
    assert m["heading_error"] == pytest.approx(0.05)
    assert m["num_samples"] == 2
    per = metrics_by_command(constant_velocity_trajectory(status), gt, np.array([1, 0]))["per_command"]
    assert set(per) == {"left", "forward"}
    assert per["forward"]["l2_4s"] == pytest.approx(4.0) and per["left"]["l2_4s"] == pytest.approx(2.0)


def test_heading_error_wraps_around_pi():
    pred = np.zeros((1, 8, 3))
    gt = np.zeros((1, 8, 3))
    pred[..., 2] = math.pi - 0.05
    gt[..., 2] = -math.pi + 0.05
    assert trajectory_metrics(pred, gt)["heading_error"] == pytest.approx(0.1)


def test_ego_status_accuracy_counts_only_existing_frames():
    acc = EgoStatusAccumulator()
    target = np.zeros((1, 3, 8), np.float32)
    target[0, :, 1] = 1  # forward
    target[0, :, 4] = [1.0, 2.0, 3.0]
    logits = np.zeros((1, 3, 4))
    logits[0, 0, 1] = logits[0, 1, 2] = logits[0, 2, 1] = 5  # frame 1 wrong
    vel = np.zeros((1, 3, 2))
    vel[0, :, 0] = [1.0, 2.0, 0.0]  # frame 2 off by 3 in vx (but masked out)
    acc.add(logits, vel, np.zeros((1, 3, 2)), target, np.array([[True, True, False]]))
    r = acc.result()
    assert r["num_frames"] == 2 and r["command_accuracy"] == pytest.approx(0.5)
    assert r["velocity_mae"] == pytest.approx(0.0) and r["acceleration_mae"] == pytest.approx(0.0)
