"""The scene-kind classifier (latentwam.scene_kinds) on hand-made futures of each kind, its precedence and its
threshold edges, and `wam-train eval`'s ``by_scene_kind`` breakdown: on synthetic arrays and through the real
eval on the session's demo cache."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from cache.reader import CacheReader
from cache.sample import COMMAND_NAMES
from latentwam.errors import LatentWAMError
from latentwam.evaluate import (constant_velocity_trajectory, evaluate, format_report, metrics_by_scene_kind, predict,
                                trajectory_metrics)
from latentwam.scene_kinds import (DEFAULT_THRESHOLDS, KINDS, SceneKindError, SceneKindThresholds,
                                   arc_free_lateral_offset, classify, future_speeds)

DT = 0.5


def _status(v0: float, command: int = 1, vy: float = 0.0) -> np.ndarray:
    """(8,) ego status [command one-hot, vx, vy, ax, ay] at speed v0 along x."""
    s = np.zeros(8, np.float32)
    s[command] = 1
    s[4:6] = v0, vy
    return s


def _drive(speeds, headings_deg) -> np.ndarray:
    """(8, 3) poses driven from the origin (heading 0) at ``speeds[k]`` over step k to heading
    ``headings_deg[k]``; each step runs along the mean of the headings at its ends, so a constant yaw rate at a
    constant speed puts the poses exactly on a circle and the finite-difference speed of step k is
    ``speeds[k]``."""
    h = np.radians(np.concatenate([[0.0], np.asarray(headings_deg, np.float64)]))  # (9,)
    mid = (h[:-1] + h[1:]) / 2  # (8,)
    steps = np.asarray(speeds, np.float64)[:, None] * DT * np.stack([np.cos(mid), np.sin(mid)], -1)  # (8, 2)
    return np.concatenate([np.cumsum(steps, 0), h[1:, None]], -1)


def _kind(traj, status, thresholds=DEFAULT_THRESHOLDS) -> str:
    return KINDS[int(classify(traj[None], status[None], thresholds)[0])]


STRAIGHT = np.zeros(8)
RAMP_LEFT = np.linspace(7.5, 60, 8)  # a 60 degree left turn
LANE_CHANGE = 8.0 * np.sin(np.pi * np.arange(1, 9) / 8)  # heading up to 8 degrees and back to 0

STOP = _drive([7, 5.5, 4, 2.5, 1.2, 0.4, 0, 0], STRAIGHT)
START = _drive([0.2, 0.8, 1.5, 2.2, 3, 3.8, 4.5, 5], STRAIGHT)
CRUISE = _drive(np.full(8, 10.0), STRAIGHT)


# --------------------------------------------------------------------------------------- one of each kind


def test_each_hand_made_future_is_its_kind():
    lane_change = _drive(np.full(8, 10.0), LANE_CHANGE)
    assert lane_change[-1, 1] > 3.0 and abs(lane_change[-1, 2]) < 1e-9  # 3+ m to the left, heading back to 0
    cases = {
        "a stop from 8 m/s": (STOP, _status(8.0), "stopping"),
        "a start from rest": (START, _status(0.0), "starting"),
        "a left turn": (_drive(np.full(8, 6.0), RAMP_LEFT), _status(6.0, command=0), "turning"),
        "a right turn": (_drive(np.full(8, 6.0), -RAMP_LEFT), _status(6.0, command=2), "turning"),
        "a lane change left": (lane_change, _status(10.0), "lateral"),
        "a lane change right": (_drive(np.full(8, 10.0), -LANE_CHANGE), _status(10.0), "lateral"),
        "a steady cruise": (CRUISE, _status(10.0), "steady"),
        "standing still": (np.zeros((8, 3)), _status(0.0), "steady"),
    }
    for name, (traj, status, expected) in cases.items():
        assert _kind(traj, status) == expected, name
    trajs = np.stack([c[0] for c in cases.values()])  # (8, 8, 3): the same, as one batch
    statuses = np.stack([c[1] for c in cases.values()])
    assert [KINDS[k] for k in classify(trajs, statuses)] == [c[2] for c in cases.values()]


def test_a_steady_curve_is_not_a_lane_change_although_it_ends_metres_aside():
    """Heading 10 degrees at 4 s at a constant yaw rate: 3.5 m to the left, all of it explained by the arc."""
    curve = _drive(np.full(8, 10.0), np.linspace(1.25, 10, 8))
    assert curve[-1, 1] > 3.0
    assert abs(arc_free_lateral_offset(curve[None])[0]) < 1e-9
    assert _kind(curve, _status(10.0)) == "steady"


def test_future_speeds_are_finite_differences_from_the_current_pose():
    np.testing.assert_allclose(future_speeds(STOP[None])[0], [7, 5.5, 4, 2.5, 1.2, 0.4, 0, 0], atol=1e-12)
    turn = _drive(np.full(8, 6.0), RAMP_LEFT)
    np.testing.assert_allclose(future_speeds(turn[None])[0], 6.0)  # the speed along a curve, not along x


# --------------------------------------------------------------------------------------------- precedence


def test_a_sample_of_two_kinds_takes_the_first_in_the_precedence_order():
    assert KINDS == ("stopping", "starting", "turning", "lateral", "steady")
    stop_turning = _drive([6, 5, 4, 3, 2, 1, 0.3, 0], RAMP_LEFT)
    start_turning = _drive([0.2, 0.8, 1.5, 2.2, 3, 3.8, 4.5, 5], RAMP_LEFT)
    stop_lane_change = _drive([12, 11, 10, 9, 7, 5, 2, 0.2], LANE_CHANGE)
    assert stop_lane_change[-1, 1] > 1.0
    # Without the speed rule (a rest speed of 0: nothing is ever below it) each is its other kind ...
    no_speed_rule = SceneKindThresholds(stop_speed_mps=0.0, move_off_speed_mps=100.0)
    assert _kind(stop_turning, _status(6.0), no_speed_rule) == "turning"
    assert _kind(start_turning, _status(0.0), no_speed_rule) == "turning"
    assert _kind(stop_lane_change, _status(12.0), no_speed_rule) == "lateral"
    # ... with it, the speed change wins.
    assert _kind(stop_turning, _status(6.0)) == "stopping"
    assert _kind(start_turning, _status(0.0)) == "starting"
    assert _kind(stop_lane_change, _status(12.0)) == "stopping"


# -------------------------------------------------------------------------------------------- threshold edges


def _stop_to(v_min, v0=8.0):
    return _drive([7, 5, 3, 2, 1, v_min, v_min, v_min], STRAIGHT), _status(v0)


def test_stopping_edges():
    assert _kind(*_stop_to(0.499)) == "stopping"
    assert _kind(*_stop_to(0.501)) == "steady"  # slowed to a crawl, never below the rest speed
    creep_to_rest = _drive([0.45, 0.4, 0.3, 0.2, 0.1, 0, 0, 0], STRAIGHT)
    assert _kind(creep_to_rest, _status(0.5)) == "steady"  # at 0.5 m/s the ego already is at rest: not a stop
    assert _kind(creep_to_rest, _status(0.501)) == "stopping"
    assert _kind(_stop_to(0.0)[0], _status(0.3, vy=0.45)) == "stopping"  # the speed is |(vx, vy)|, 0.54 m/s


def _start_to(v_max, v0=0.0):
    return _drive([0.1, 0.3, 0.5, 0.7, 0.9, v_max, v_max, v_max], STRAIGHT), _status(v0)


def test_starting_edges():
    assert _kind(*_start_to(1.001)) == "starting"
    assert _kind(*_start_to(0.999)) == "steady"  # rolls, never reaches the move-off speed
    speed_up = _drive([0.6, 0.8, 1.0, 1.2, 1.4, 1.6, 1.8, 2.0], STRAIGHT)
    assert _kind(speed_up, _status(0.5)) == "starting"  # 0.5 m/s is still rest
    assert _kind(speed_up, _status(0.501)) == "steady"  # already moving: a speed-up, not a start


def test_turning_edges():
    for deg, expected in ((15.01, "turning"), (14.99, "steady"), (-15.01, "turning"), (-14.99, "steady")):
        arc = _drive(np.full(8, 8.0), np.linspace(deg / 8, deg, 8))  # a steady curve: never lateral
        assert _kind(arc, _status(8.0)) == expected, deg
    full_circle = _drive(np.full(8, 8.0), np.full(8, 0.0))
    full_circle[-1, 2] = 2 * math.pi  # a heading of 360 degrees wraps to 0: no turn
    assert _kind(full_circle, _status(8.0)) == "steady"


def _offset_last_pose(residual_m, heading_deg=0.0):
    """CRUISE whose last pose has ``heading_deg`` and lies ``residual_m`` left of that heading's arc."""
    traj = CRUISE.copy()
    h = math.radians(heading_deg)
    traj[-1, 1] = residual_m + traj[-1, 0] * math.tan(h / 2)
    traj[-1, 2] = h
    return traj


def test_lateral_edges():
    assert _kind(_offset_last_pose(1.01), _status(10.0)) == "lateral"
    assert _kind(_offset_last_pose(0.99), _status(10.0)) == "steady"
    assert _kind(_offset_last_pose(-1.01), _status(10.0)) == "lateral"  # to the right
    np.testing.assert_allclose(arc_free_lateral_offset(_offset_last_pose(3.0, 4.0)[None]), [3.0])
    assert _kind(_offset_last_pose(3.0, 4.99), _status(10.0)) == "lateral"
    assert _kind(_offset_last_pose(3.0, 5.01), _status(10.0)) == "steady"  # a lasting heading change
    assert _kind(_offset_last_pose(3.0, -5.01), _status(10.0)) == "steady"


def test_an_unknown_current_speed_is_neither_stopping_nor_starting():
    status = _status(0.0)
    status[4] = np.nan
    assert _kind(STOP, status) == "steady" and _kind(START, status) == "steady"


def test_thresholds_are_frozen_validated_and_typed_errors():
    t = SceneKindThresholds()
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.stop_speed_mps = 1.0  # type: ignore[misc]
    for bad in ({"turn_heading_deg": -1.0}, {"lateral_offset_m": float("nan")}, {"min_samples": 0},
                {"move_off_speed_mps": 0.2}, {"settled_heading_deg": 20.0}):
        with pytest.raises(SceneKindError):
            SceneKindThresholds(**bad)
    with pytest.raises(SceneKindError, match=r"\(N, 8, 3\)") as err:
        classify(np.zeros((2, 8, 2)), np.zeros((2, 8)))
    assert isinstance(err.value, LatentWAMError) and isinstance(err.value, ValueError)
    with pytest.raises(SceneKindError):
        classify(np.zeros((2, 8, 3)), np.zeros((3, 8)))


# ----------------------------------------------------------------------------------- the breakdown, arrays


def _synthetic_eval(n_stop=6, n_cruise=7, n_turn=2):
    """Targets of three kinds, with commands, and two planners' plans of them."""
    rng = np.random.default_rng(0)
    gt = np.stack([STOP] * n_stop + [CRUISE] * n_cruise + [_drive(np.full(8, 6.0), RAMP_LEFT)] * n_turn)
    status = np.stack([_status(8.0)] * n_stop + [_status(10.0)] * n_cruise + [_status(6.0)] * n_turn)
    cmd = np.array(([1] * n_stop) + ([1, 3] * n_cruise)[:n_cruise] + [0] * n_turn)
    plans = {"model": gt + rng.normal(0, 0.5, gt.shape), "constant_velocity": constant_velocity_trajectory(status)}
    return plans, gt, cmd, status


def test_breakdown_counts_add_up_and_each_group_is_its_subsets_metrics():
    plans, gt, cmd, status = _synthetic_eval()
    sk = metrics_by_scene_kind(plans, gt, cmd, status)
    assert sk["thresholds"] == dataclasses.asdict(SceneKindThresholds()) and sk["precedence"] == list(KINDS)
    assert list(sk["kinds"]) == list(KINDS) and list(sk["commands"]) == list(COMMAND_NAMES)
    assert {k: g["num_samples"] for k, g in sk["kinds"].items()} == {"stopping": 6, "starting": 0, "turning": 2,
                                                                     "lateral": 0, "steady": 7}
    assert {k: g["num_samples"] for k, g in sk["commands"].items()} == {"left": 2, "forward": 10, "right": 0,
                                                                        "unknown": 3}
    for section, labels in (("kinds", classify(gt, status)), ("commands", cmd)):
        for i, (name, g) in enumerate(sk[section].items()):
            sel = labels == i
            if sel.sum() < 5:
                assert g == {"num_samples": int(sel.sum()), "too_few_samples": True}, name
                continue
            assert g["too_few_samples"] is False and set(g) == {"num_samples", "too_few_samples", *plans}
            for planner, pred in plans.items():
                assert g[planner] == trajectory_metrics(pred[sel], gt[sel]), (name, planner)
    json.dumps(sk)  # JSON-ready
    sk1 = metrics_by_scene_kind(plans, gt, cmd, status, SceneKindThresholds(min_samples=2))
    assert sk1["kinds"]["turning"]["too_few_samples"] is False  # 2 samples are enough with min_samples 2


def test_report_table_prints_counts_and_says_too_few_instead_of_a_number():
    plans, gt, cmd, status = _synthetic_eval()
    sk = metrics_by_scene_kind(plans, gt, cmd, status)
    metrics = {k: {**trajectory_metrics(p, gt), "per_command": {}, "ego_status": None} for k, p in plans.items()}
    r = {"checkpoint": "c.pt", "step": 1, "cache": "x.zarr", "subset": "all samples", "num_samples": len(gt),
         "skipped_without_target": 0, **metrics, "ego_mlp": None, "by_scene_kind": sk}
    lines = format_report(r).splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("L2@4s [m] by kind"))
    assert lines[head].split()[-3:] == ["n", "model", "CV"]  # only the planners this evaluation has
    rows = {line[:22].strip(): line[22:].split() for line in lines[head + 1:head + 10]}
    stop = sk["kinds"]["stopping"]
    assert rows["stopping"] == ["6", f"{stop['model']['l2_4s']:.3f}", f"{stop['constant_velocity']['l2_4s']:.3f}"]
    assert rows["turning"] == ["2", "too", "few", "samples", "(<", "5)"]
    assert rows["command unknown"] == ["3", "too", "few", "samples", "(<", "5)"]
    assert "stopping (< 0.5 m/s from above)" in lines[head - 1] and "turning (> 15 deg)" in lines[head - 1]


# ------------------------------------------------------------------------------- the breakdown, real eval


@pytest.mark.slow
def test_eval_breaks_every_planner_down_by_kind_and_command_on_the_demo_cache(trainer_cache, trained_run):
    path, _, _ = trainer_cache
    r = evaluate(str(trained_run), str(path), batch_size=3, ego_status=False)  # every sample, all planners
    sk = r["by_scene_kind"]
    n = r["num_samples"]
    assert sum(g["num_samples"] for g in sk["kinds"].values()) == n > 0
    assert sum(g["num_samples"] for g in sk["commands"].values()) == n
    for c, g in sk["commands"].items():
        assert g["num_samples"] == r["model"]["per_command"].get(c, {"num_samples": 0})["num_samples"], c
    planners = {"model", "constant_velocity", "ego_mlp", "images_grey", "images_shuffled"}
    assert all(r[p] for p in planners)  # the training cache is here: the ego MLP was fitted
    # Independently: the cache's own targets and ego status, the planner's plans from `predict`.
    reader = CacheReader(path, images=False, features=False)
    b = reader.get_batch(np.arange(len(reader)))
    valid = b["trajectory_valid"].astype(bool)
    gt = b["trajectory"][valid]  # (N, 8, 3)
    status = b["ego_status"][np.arange(len(valid)), b["current_index"]][valid]  # (N, 8)
    plans = predict(str(trained_run), str(path), batch_size=4)
    model = np.stack([plans[t] for t, v in zip(reader.tokens, valid) if v])  # (N, 8, 3)
    kinds = classify(gt, status)
    reported = 0
    for k, (name, g) in enumerate(sk["kinds"].items()):
        sel = kinds == k
        assert g["num_samples"] == int(sel.sum()), name
        assert g["too_few_samples"] is bool(sel.sum() < SceneKindThresholds().min_samples), name
        if g["too_few_samples"]:
            assert set(g) == {"num_samples", "too_few_samples"}, name
            continue
        reported += 1
        assert set(g) == {"num_samples", "too_few_samples", *planners}
        cv = trajectory_metrics(constant_velocity_trajectory(status[sel]), gt[sel])
        mine = trajectory_metrics(model[sel], gt[sel])
        for key in ("l2_1s", "l2_2s", "l2_3s", "l2_4s", "ade", "fde"):
            assert g["constant_velocity"][key] == pytest.approx(cv[key], rel=1e-9), (name, key)
            assert g["model"][key] == pytest.approx(mine[key], rel=1e-4), (name, key)  # another batching
        assert all(g[p]["num_samples"] == g["num_samples"] for p in planners)
    assert reported >= 1  # the demo world has at least one kind with enough samples
    text = format_report(r)
    assert "L2@4s [m] by kind" in text and "too few samples (< 5)" in text
    json.dumps(r)
