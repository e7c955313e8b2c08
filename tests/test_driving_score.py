"""The NAVSIM-style score (latentwam.driving_score) on constructed scenes: each sub-score passes the plan that
keeps its rule and fails the one that breaks it, and each test also flips the scene's one fact the rule reads
(the light's colour, the object's class, the road's width...) to show that the verdict comes from that fact.
Also: the Savitzky-Golay derivatives, the aggregate, the human-penalty filter and a metric
cache without a map."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cache.metric_cache import NUM_STEPS, MetricCache
from latentwam import driving_score as ds
from navsim_io.annotations import BOX_CLASSES

T = 0.5 * np.arange(1, 9)  # (8,) pose times [s]


def straight(speed: float, stop_at: float | None = None, y: float = 0.0) -> np.ndarray:
    """(8, 3) poses along x at ``speed`` (ending at rest ``stop_at`` metres ahead, when given, with a smooth
    braking profile), drifting linearly to lateral offset ``y`` by 4 s."""
    x = speed * T
    if stop_at is not None:  # constant deceleration from ``speed`` to rest at ``stop_at``
        decel = speed * speed / (2 * stop_at)
        t_stop = speed / decel
        tt = np.minimum(T, t_stop)
        x = speed * tt - 0.5 * decel * tt * tt
    poses = np.zeros((8, 3))
    poses[:, 0] = x
    poses[:, 1] = y * T / T[-1]
    return poses


def scene(*, boxes=(), stop_lines=(), half_width=3.6, has_map=True, human=None, speed=8.0) -> MetricCache:
    """A one-sample metric cache on a straight road along x (centre line y = 0 from -20 to 150 m): ``boxes``
    as (class, x, y, yaw, length, width, [vx]) present at every step (moving at vx m/s along x when given),
    ``stop_lines`` as (x, red) across the road, the human trajectory (default: a stop 12 m ahead, which
    keeps every rule in these scenes but comfort (tracked from the scene's zero acceleration, it brakes with more
    jerk than nuPlan's bound), so that the human-penalty filter forgives the plan nothing but comfort)."""
    if human is None:
        human = straight(speed, stop_at=12.0) if speed > 0 else np.zeros((8, 3))
    box_rows = []
    for track, (cls, x, y, yaw, length, width, *v) in enumerate(boxes):
        vx = v[0] if v else 0.0
        for k in range(NUM_STEPS):
            box_rows.append((k, (x + vx * 0.5 * k, y, yaw), (length, width), BOX_CLASSES.index(cls), track))
    line = np.stack([np.arange(-20.0, 151.0, 1.0), np.zeros(171)], -1) if has_map else np.zeros((0, 2))
    arrays = {
        "token": np.array(["t0"]), "log_name": np.array(["log"]),
        "ego_velocity": np.array([[speed, 0.0]]), "ego_acceleration": np.zeros((1, 2)),
        "human_trajectory": human[None], "human_valid": np.array([True]), "has_map": np.array([has_map]),
        "road_half_width": np.array([half_width if has_map else np.nan]), "scene_label": np.array([""]),
        "box_offsets": np.array([0, len(box_rows)]),
        "box_step": np.array([r[0] for r in box_rows], np.int8).reshape(-1),
        "box_pose": np.array([r[1] for r in box_rows], np.float64).reshape(-1, 3),
        "box_size": np.array([r[2] for r in box_rows], np.float64).reshape(-1, 2),
        "box_class": np.array([r[3] for r in box_rows], np.int8).reshape(-1),
        "box_track": np.array([r[4] for r in box_rows], np.int32).reshape(-1),
        "road_offsets": np.array([0, len(line)]), "road_centerline": line,
        "stop_offsets": np.array([0, len(stop_lines) if has_map else 0]),
        "stop_line": np.array([[x, -half_width, x, half_width] for x, _ in stop_lines] if has_map else [],
                              np.float64).reshape(-1, 4),
        "stop_red": np.array([[red] * NUM_STEPS for _, red in stop_lines] if has_map else [], bool
                             ).reshape(-1, NUM_STEPS),
    }
    return MetricCache(arrays, {"box_classes": list(BOX_CLASSES), "labels": []})


def score(mc: MetricCache, plan: np.ndarray, cfg: ds.DrivingScoreConfig = ds.DEFAULT_CONFIG) -> dict[str, float]:
    out = ds.score_plans({"plan": plan[None]}, mc, np.array([0]), cfg)["plan"]
    return {k: float(v[0]) for k, v in out.items()}


# ---------------------------------------------------------------------------------------------- the rules


def test_traffic_light_compliance_fails_through_a_red_stop_line_and_passes_a_stop_before_it():
    red_gate = scene(stop_lines=[(30.0, True)])
    through, stops = straight(8.0), straight(8.0, stop_at=24.0)  # front bumper 4.05 m ahead: stops ~2 m short
    assert score(red_gate, through)["traffic_light_compliance"] == 0.0
    assert score(red_gate, stops)["traffic_light_compliance"] == 1.0
    # the same line, green: driving through it is compliant (the light's state decides, not the line)
    assert score(scene(stop_lines=[(30.0, False)]), through)["traffic_light_compliance"] == 1.0
    # the score of the red-light run: TLC multiplies the aggregate to 0
    assert score(red_gate, through)["score"] == 0.0


def test_collision_with_a_trailer_is_half_and_with_a_vehicle_zero_and_a_stop_in_time_none():
    trailer = ("generic_object", 25.0, 0.0, 0.0, 4.0, 2.4)
    hits = score(scene(boxes=[trailer]), straight(8.0))
    assert hits["no_at_fault_collisions"] == 0.5  # a static object: NAVSIM's 0.5
    assert math.isclose(hits["score"], 0.5 * (5 * hits["ego_progress"] + 5 * hits["time_to_collision_within_bound"]
                                              + 2 * hits["comfort"]) / 12)
    assert score(scene(boxes=[trailer]), straight(8.0, stop_at=16.0))["no_at_fault_collisions"] == 1.0
    parked = ("vehicle", 25.0, 0.0, 0.0, 4.0, 2.0)
    assert score(scene(boxes=[parked]), straight(8.0))["no_at_fault_collisions"] == 0.0  # an agent: 0
    # the same box beside the lane is not hit: the geometry decides
    beside = ("vehicle", 25.0, 4.0, 0.0, 4.0, 2.0)
    assert score(scene(boxes=[beside]), straight(8.0))["no_at_fault_collisions"] == 1.0


def test_a_vehicle_running_into_the_ego_from_behind_or_into_a_stopped_ego_is_not_its_fault():
    # The human-penalty filter is off here: the logged trajectories are hit too, and would forgive the plan.
    cfg = ds.DrivingScoreConfig(human_penalty_filter=False)
    chaser = ("vehicle", -12.0, 0.0, 0.0, 4.5, 2.0, 12.0)  # 12 m/s from 12 m behind, the ego at 4 m/s
    assert score(scene(boxes=[chaser], speed=4.0), straight(4.0), cfg)["no_at_fault_collisions"] == 1.0
    # ... also while the ego is off the road (a 1-m road), where a side contact would be its fault
    narrow = scene(boxes=[chaser], speed=4.0, half_width=1.0)
    assert score(narrow, straight(4.0), cfg)["no_at_fault_collisions"] == 1.0
    oncoming = ("vehicle", 45.0, 0.0, math.pi, 4.5, 2.0, -12.0)  # drives in the ego's lane towards it
    stopped = np.zeros((8, 3))
    assert score(scene(boxes=[oncoming], speed=0.0), stopped, cfg)["no_at_fault_collisions"] == 1.0
    # the same oncoming vehicle meets a moving ego head-on: at fault (front bumper)
    assert score(scene(boxes=[oncoming], speed=8.0), straight(8.0), cfg)["no_at_fault_collisions"] == 0.0


def test_drivable_area_fails_when_a_corner_leaves_the_road():
    assert score(scene(), straight(8.0))["drivable_area_compliance"] == 1.0
    off = straight(8.0, y=4.0)  # the box's left side (y + 1.15 m) beyond the 3.6 m edge
    assert score(scene(), off)["drivable_area_compliance"] == 0.0
    assert score(scene(half_width=6.0), off)["drivable_area_compliance"] == 1.0  # a wider road holds it


def test_time_to_collision_fails_when_closing_in_on_an_object_it_does_not_hit():
    box = ("generic_object", 21.0, 0.0, 0.0, 2.0, 2.4)  # rear face at 20.0 m
    plan = straight(8.0, stop_at=14.0)  # tracked, the ego lags the plan: its front bumper reaches 19.7 m at 4 s
    # (no contact), still at 0.4 m/s; at 3 s it is 0.6 m short at 0.8 m/s, which 0.9 s at that speed closes
    s = score(scene(boxes=[box]), plan)
    assert s["no_at_fault_collisions"] == 1.0
    assert s["time_to_collision_within_bound"] == 0.0
    far = ("generic_object", 60.0, 0.0, 0.0, 2.0, 2.4)  # the same object out of reach
    assert score(scene(boxes=[far]), plan)["time_to_collision_within_bound"] == 1.0


def test_ego_progress_is_relative_to_the_logged_trajectory_and_one_below_five_metres():
    mc = scene(speed=8.0, human=straight(8.0))  # the human drives 32 m
    out = ds.score_plans({"plan": straight(4.0)[None]}, mc, np.array([0]))
    # a plan slowing from 8 m/s to cover 16 m: tracked, the ego lags the deceleration and makes ~20 m; EP is its
    # progress over the human's (both of the box centre along the road)
    plan, human = out["plan"], out["human"]
    assert human["progress"][0] == pytest.approx(32.0, abs=0.01)
    assert plan["ego_progress"][0] == pytest.approx(plan["progress"][0] / human["progress"][0])
    assert 0.55 < plan["ego_progress"][0] < 0.7
    assert score(mc, straight(8.0))["ego_progress"] == pytest.approx(1.0)
    crawl = scene(speed=1.0, human=straight(1.0))  # the human makes 4 m: below NAVSIM's 5 m, every EP is 1
    assert score(crawl, straight(0.5))["ego_progress"] == 1.0


def test_comfort_fails_a_hard_brake_and_passes_cruising():
    cfg = ds.DrivingScoreConfig(human_penalty_filter=False)  # the scene's human fails comfort (see ``scene``)
    assert score(scene(), straight(8.0), cfg)["comfort"] == 1.0
    hard = straight(8.0, stop_at=4.0)  # 8 m/s to rest in 4 m: tracked, -5.4 m/s^2, beyond nuPlan's -4.05
    assert score(scene(), hard, cfg)["comfort"] == 0.0
    gentle = straight(8.0, stop_at=20.0)  # 1.6 m/s^2
    assert score(scene(), gentle, cfg)["comfort"] == 1.0
    # with the filter, the human's own failure forgives the hard brake (NAVSIM's human-penalty filter)
    assert score(scene(), hard)["comfort"] == 1.0


def test_human_penalty_filter_forgives_what_the_logged_trajectory_fails_too():
    parked = ("vehicle", 25.0, 0.0, 0.0, 4.0, 2.0)
    mc = scene(boxes=[parked], human=straight(8.0))  # the human itself drives into it: its NC is 0
    assert score(mc, straight(8.0))["no_at_fault_collisions"] == 1.0
    off = ds.DrivingScoreConfig(human_penalty_filter=False)
    assert score(mc, straight(8.0), off)["no_at_fault_collisions"] == 0.0
    # only an exact 0 is forgiven (NAVSIM): a human hitting a static object (0.5) leaves the plan its 0.5
    trailer = ("generic_object", 25.0, 0.0, 0.0, 4.0, 2.4)
    assert score(scene(boxes=[trailer], human=straight(8.0)), straight(8.0))["no_at_fault_collisions"] == 0.5


def test_without_a_map_the_map_sub_scores_and_the_aggregate_are_unavailable():
    mc = scene(has_map=False, boxes=[("generic_object", 25.0, 0.0, 0.0, 4.0, 2.4)])
    out = ds.score_plans({"plan": straight(8.0)[None]}, mc, np.array([0]))["plan"]
    assert np.isnan(out["drivable_area_compliance"]).all() and np.isnan(out["score"]).all()
    summary = ds.summarize(out)
    assert set(summary["unavailable"]) == {*ds.NEEDS_MAP, "score"}
    assert summary["no_at_fault_collisions"] == 0.5  # the logs' boxes still score collisions


def test_plans_for_samples_the_metric_cache_lacks_are_refused():
    with pytest.raises(ds.DrivingScoreError, match="no metric-cache entry"):
        ds.score_plans({"plan": straight(8.0)[None]}, scene(), np.array([-1]))
    with pytest.raises(ds.DrivingScoreError, match="shape"):
        ds.score_plans({"plan": straight(8.0)}, scene(), np.array([0]))


# ---------------------------------------------------------------------------------------------- the parts


def test_savgol_matrix_is_exact_on_polynomials_of_its_order():
    t = 0.1 * np.arange(41)
    x = 3.0 * t ** 2 - t + 2.0
    np.testing.assert_allclose(ds.savgol_matrix(41, 8, 2, 0, 0.1) @ x, x, atol=1e-9)
    np.testing.assert_allclose(ds.savgol_matrix(41, 15, 2, 1, 0.1) @ x, 6.0 * t - 1.0, atol=1e-8)
    np.testing.assert_allclose(ds.savgol_matrix(41, 5, 3, 2, 0.1) @ x, 6.0, atol=1e-6)


def test_convex_overlap_of_boxes_and_segments():
    a = ds.box_corners(np.array(0.0), np.array(0.0), np.array(0.0), 2.0, 2.0)  # (4, 2)
    b = ds.box_corners(np.array(1.9), np.array(0.0), np.array(math.pi / 4), 2.0, 2.0)
    c = ds.box_corners(np.array(3.5), np.array(0.0), np.array(0.0), 2.0, 2.0)
    assert ds.convex_overlap(a, b) and not ds.convex_overlap(a, c)
    crossing = np.array([[0.5, -5.0], [0.5, 5.0]])
    assert ds.convex_overlap(a, crossing) and not ds.convex_overlap(a, crossing + [2.0, 0.0])
